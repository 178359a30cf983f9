//! The charts, each as SVG and PNG from one drawing function (plotters, with an embedded font so no
//! system font library is needed), and the report's images, PNG only: the reference's frames, the
//! crops of each run's middle frame, and where AMQS put its samples.

use std::path::Path;
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;

use super::label::as_named;
use super::reference::Reference;
use super::{ExperimentError, Plan, RunResult, TABLE2, paper_faults};
use gridlight_master::fault::FaultModel;
use gridlight_master::keys::{LostWork, Method};
use gridlight_proto::settings::Sampler;

/// DejaVu Sans (Bitstream Vera licence, `assets/fonts/DejaVu-LICENSE.txt`).
static FONT: &[u8] = include_bytes!("../assets/fonts/DejaVuSans.ttf");
const SANS: &str = "sans-serif";

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        if plotters::style::register_font(SANS, FontStyle::Normal, FONT).is_err() {
            // The font is compiled in; failing to parse it is a build defect.
            panic!("the embedded font does not parse");
        }
    });
}

/// Axis numbers without float noise: three significant digits, no trailing zeros.
fn num(v: &f64) -> String {
    if *v == 0.0 {
        return "0".into();
    }
    let digits = (2 - v.abs().log10().floor() as i32).max(0) as usize;
    let s = format!("{v:.digits$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// The legend box every line chart uses.
fn legend<'a, DB: DrawingBackend + 'a, CT: plotters::coord::CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
) -> DrawResult<DB> {
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font((SANS, 13))
        .position(SeriesLabelPosition::UpperRight)
        .draw()
}

type DrawResult<DB> = Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// Draws the same chart into `<stem>.svg` and `<stem>.png`.
fn both(
    dir: &Path,
    stem: &str,
    size: (u32, u32),
    draw_svg: impl Fn(DrawingArea<SVGBackend, Shift>) -> DrawResult<SVGBackend>,
    draw_png: impl Fn(DrawingArea<BitMapBackend, Shift>) -> DrawResult<BitMapBackend>,
) -> Result<(), ExperimentError> {
    register_font();
    let svg = dir.join(format!("{stem}.svg"));
    let png = dir.join(format!("{stem}.png"));
    {
        let root = SVGBackend::new(&svg, size).into_drawing_area();
        draw_svg(root.clone())
            .map_err(|e| ExperimentError::Plot(format!("{}: {e}", svg.display())))?;
        root.present()
            .map_err(|e| ExperimentError::Plot(format!("{}: {e}", svg.display())))?;
    }
    {
        let root = BitMapBackend::new(&png, size).into_drawing_area();
        draw_png(root.clone())
            .map_err(|e| ExperimentError::Plot(format!("{}: {e}", png.display())))?;
        root.present()
            .map_err(|e| ExperimentError::Plot(format!("{}: {e}", png.display())))?;
    }
    Ok(())
}

/// A colour per combination: MQS blues, AMQS greens/purples, ETPF reds/oranges, darker for more
/// faults.
fn colour(r: &RunResult, i: usize) -> RGBColor {
    const MQS: [RGBColor; 4] = [
        RGBColor(31, 119, 180),
        RGBColor(23, 190, 207),
        RGBColor(44, 160, 44),
        RGBColor(9, 60, 120),
    ];
    const AMQS: [RGBColor; 4] = [
        RGBColor(0, 128, 0),
        RGBColor(148, 103, 189),
        RGBColor(80, 80, 80),
        RGBColor(96, 40, 140),
    ];
    const ETPF: [RGBColor; 4] = [
        RGBColor(214, 39, 40),
        RGBColor(255, 127, 14),
        RGBColor(188, 189, 34),
        RGBColor(140, 30, 60),
    ];
    let k = paper_faults::ALL
        .iter()
        .position(|f| *f == r.faults)
        .unwrap_or(i % 4);
    let c = match r.method {
        Method::Mqs => MQS[k],
        Method::Amqs => AMQS[k],
        Method::Etpf => ETPF[k],
    };
    // Independent samples in a paler shade of the same run's colour, discarded work in a darker one.
    let c = if r.sampler == Sampler::Independent {
        RGBColor(
            ((c.0 as u16 + 255) / 2) as u8,
            ((c.1 as u16 + 255) / 2) as u8,
            ((c.2 as u16 + 255) / 2) as u8,
        )
    } else {
        c
    };
    if r.lost_work == LostWork::Discard {
        RGBColor(
            (c.0 as u16 * 3 / 5) as u8,
            (c.1 as u16 * 3 / 5) as u8,
            (c.2 as u16 * 3 / 5) as u8,
        )
    } else {
        c
    }
}

fn label(r: &RunResult) -> String {
    let l = if r.scenario == TABLE2 {
        format!(
            "{}-{}",
            r.method.label().to_uppercase(),
            r.faults.label().to_uppercase()
        )
    } else {
        format!("{} {}", r.method.label().to_uppercase(), r.scenario)
    };
    let l = if r.sampler == Sampler::Independent {
        l + " (indep.)"
    } else {
        l
    };
    if r.lost_work == LostWork::Discard {
        l + " discard"
    } else {
        l
    }
}

/// The runs of one configuration, one per seed (the first is the chart's representative).
type Group = Vec<RunResult>;

/// The runs grouped by configuration (all but the seed), in the order they were made.
fn groups(runs: &[RunResult]) -> Vec<Group> {
    let mut out: Vec<Group> = Vec::new();
    for r in runs {
        let key = |x: &RunResult| {
            (
                x.method,
                x.faults,
                x.sampler,
                x.lost_work,
                x.scenario.clone(),
                x.reconstruction(),
            )
        };
        match out.iter_mut().find(|g| key(&g[0]) == key(r)) {
            Some(g) => g.push(r.clone()),
            None => out.push(vec![r.clone()]),
        }
    }
    out
}

/// Each configuration's RMSE per frame: the mean over its seeds, with the band from the lowest to
/// the highest seed where there are several.
fn rmse_per_frame<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    groups: &[Group],
    first_frame: u32,
    title: &str,
) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    let frames = groups[0][0].frame_rmse.len() as u32;
    let ymax = groups
        .iter()
        .flatten()
        .flat_map(|r| r.frame_rmse.iter().copied())
        .fold(0.0f64, f64::max)
        * 1.1;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, (SANS, 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(
            first_frame as f64..(first_frame + frames - 1).max(first_frame + 1) as f64,
            0.0..ymax.max(1e-6),
        )?;
    chart
        .configure_mesh()
        .x_desc("frame")
        .y_desc("RMSE")
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_label_formatter(&num)
        .label_style((SANS, 13))
        .light_line_style(WHITE.mix(0.0))
        .draw()?;
    for (i, g) in groups.iter().enumerate() {
        let c = colour(&g[0], i);
        let x = |f: usize| (first_frame + f as u32) as f64;
        let at = |f: usize| g.iter().map(move |r| r.frame_rmse[f]);
        if g.len() > 1 {
            let lo = (0..frames as usize).map(|f| (x(f), at(f).fold(f64::MAX, f64::min)));
            let hi = (0..frames as usize)
                .rev()
                .map(|f| (x(f), at(f).fold(0.0, f64::max)));
            chart.draw_series(std::iter::once(Polygon::new(
                lo.chain(hi).collect::<Vec<_>>(),
                c.mix(0.18).filled(),
            )))?;
        }
        let n = g.len() as f64;
        let seeds = if g.len() > 1 {
            format!(" ({} seeds)", g.len())
        } else {
            String::new()
        };
        chart
            .draw_series(LineSeries::new(
                (0..frames as usize).map(|f| (x(f), at(f).sum::<f64>() / n)),
                c.stroke_width(2),
            ))?
            .label(label(&g[0]) + &seeds)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
    }
    legend(&mut chart)
}

/// Viridis-like: dark blue → green → yellow.
fn heat(t: f64) -> RGBColor {
    let stops = [
        (68.0, 1.0, 84.0),
        (59.0, 82.0, 139.0),
        (33.0, 145.0, 140.0),
        (94.0, 201.0, 98.0),
        (253.0, 231.0, 37.0),
    ];
    let t = t.clamp(0.0, 1.0) * (stops.len() - 1) as f64;
    let i = (t.floor() as usize).min(stops.len() - 2);
    let f = t - i as f64;
    let (a, b) = (stops[i], stops[i + 1]);
    let mix = |x: f64, y: f64| (x + (y - x) * f).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// Each configuration's pixels per (frame, spp), pooled over its seeds.
fn count_vs_spp<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    runs: &[RunResult],
    first_frame: u32,
    cols: usize,
) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    let (title_area, body) = root.split_vertically(36);
    title_area.titled(
        "Pixels per (frame, spp): colour = log(count)   (Fig 6)",
        (SANS, 20),
    )?;
    let rows = runs.len().div_ceil(cols);
    let cells = body.split_evenly((rows, cols));
    let smax = runs
        .iter()
        .flat_map(|r| r.spp_hist.iter().map(|h| h.len()))
        .max()
        .unwrap_or(1)
        .max(2) as u32
        - 1;
    let cmax = runs
        .iter()
        .flat_map(|r| r.spp_hist.iter().flatten().copied())
        .max()
        .unwrap_or(1)
        .max(2) as f64;
    // Bins of spp so a cell stays a few pixels tall.
    let bin = (smax / 60).max(1);
    for (r, cell) in runs.iter().zip(cells.iter()) {
        let frames = r.spp_hist.len() as u32;
        let mut chart = ChartBuilder::on(cell)
            .caption(label(r), (SANS, 15))
            .margin(6)
            .x_label_area_size(28)
            .y_label_area_size(40)
            .build_cartesian_2d(first_frame..first_frame + frames, 0u32..smax + 1)?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc("frame")
            .y_desc("spp")
            .label_style((SANS, 11))
            .draw()?;
        let mut rects = Vec::new();
        for (f, h) in r.spp_hist.iter().enumerate() {
            let mut s = 0u32;
            while (s as usize) < h.len() {
                let n: u64 = h[s as usize..((s + bin) as usize).min(h.len())]
                    .iter()
                    .sum();
                if n > 0 {
                    let t = (n as f64).ln() / cmax.ln();
                    let x = first_frame + f as u32;
                    rects.push(Rectangle::new([(x, s), (x + 1, s + bin)], heat(t).filled()));
                }
                s += bin;
            }
        }
        chart.draw_series(rects)?;
    }
    Ok(())
}

/// One line of an RMSE-against-time chart.
#[derive(Clone, Debug)]
pub struct Series {
    pub label: String,
    pub colour: RGBColor,
    pub points: Vec<(f64, f64)>,
}

/// One line per configuration: its first seed's snapshots.
fn series_of(groups: &[Group]) -> Vec<Series> {
    groups
        .iter()
        .enumerate()
        .map(|(i, g)| Series {
            label: if g.len() > 1 {
                format!("{} (seed {})", label(&g[0]), g[0].seed)
            } else {
                label(&g[0])
            },
            colour: colour(&g[0], i),
            points: g[0].curve.clone(),
        })
        .collect()
}

/// A configuration's runs as one for the Fig 6 chart: the pixels-per-spp histograms summed over seeds.
fn pooled_hist(g: &Group) -> RunResult {
    let mut r = g[0].clone();
    let frames = r.spp_hist.len();
    let depth = g
        .iter()
        .flat_map(|x| x.spp_hist.iter().map(|h| h.len()))
        .max()
        .unwrap_or(0);
    r.spp_hist = (0..frames)
        .map(|f| {
            let mut h = vec![0u64; depth];
            for x in g {
                for (s, &c) in x.spp_hist[f].iter().enumerate() {
                    h[s] += c;
                }
            }
            h
        })
        .collect();
    r
}

/// Tonemapped frames side by side, each `zoom` times, `gap` white pixels apart.
fn strip(
    frames: &[&[[f32; 3]]],
    (width, height): (u32, u32),
    zoom: u32,
    gap: u32,
) -> (u32, u32, Vec<u8>) {
    let n = frames.len() as u32;
    let (w, h) = (n * width * zoom + (n - 1) * gap, height * zoom);
    let mut img = vec![255u8; (w * h * 3) as usize];
    for (k, f) in frames.iter().enumerate() {
        let x0 = k as u32 * (width * zoom + gap);
        for y in 0..h {
            for x in 0..width * zoom {
                let c = f[((y / zoom) * width + x / zoom) as usize].map(gridlight_frames::tonemap);
                let o = ((y * w + x0 + x) * 3) as usize;
                img[o..o + 3].copy_from_slice(&c);
            }
        }
    }
    (w, h, img)
}

/// The central half (width and height) of a frame.
fn crop(frame: &[[f32; 3]], (width, height): (u32, u32)) -> Vec<[f32; 3]> {
    let (x0, y0, cw, ch) = (width / 4, height / 4, width / 2, height / 2);
    (y0..y0 + ch)
        .flat_map(|y| (x0..x0 + cw).map(move |x| frame[(y * width + x) as usize]))
        .collect()
}

/// Fig 3: the reference's first, middle and last frames. Fig 5: the middle frame's central crop for
/// each method (rows) × fault model (columns) of the first seed, sampler and lost-work policy, under
/// a row with the reference's crop. Returns the frames shown and Fig 5's rows.
pub fn frames_and_crops(
    dir: &Path,
    plan: &Plan,
    reference: &Reference,
    runs: &[RunResult],
) -> Result<(Vec<u32>, Vec<String>), ExperimentError> {
    let b = &plan.base.settings;
    let size = (b.width, b.height);
    let n = reference.frames.len();
    let picks: Vec<usize> = if n >= 3 {
        vec![0, n / 2, n - 1]
    } else {
        (0..n).collect()
    };
    let zoom = (480 / b.width).clamp(1, 8);
    let refs: Vec<&[[f32; 3]]> = picks
        .iter()
        .map(|&f| reference.frames[f].as_slice())
        .collect();
    let (w, h, img) = strip(&refs, size, zoom, 6);
    gridlight_frames::write_png(&dir.join("frames.png"), (w, h), &img)
        .map_err(ExperimentError::Invalid)?;
    let mid = n / 2;
    let f = b.frames.start + mid as u32;
    let csize = (b.width / 2, b.height / 2);
    let czoom = (240 / csize.0.max(1)).clamp(1, 8);
    let pick = |m: &Method, fault: &FaultModel| {
        runs.iter().find(|r| {
            r.method == *m
                && r.faults == as_named(fault)
                && r.seed == plan.seeds[0]
                && r.sampler == plan.samplers[0]
                && r.lost_work == plan.lost_works[0]
                && r.reconstruction() == Some(plan.reconstructions[0])
        })
    };
    let ref_crop = crop(&reference.frames[mid], size);
    let blank = vec![[1e9f32; 3]; (csize.0 * csize.1) as usize];
    let mut rows: Vec<Vec<Vec<[f32; 3]>>> = vec![
        std::iter::once(ref_crop)
            .chain(std::iter::repeat_n(
                blank.clone(),
                plan.faults.len().saturating_sub(1),
            ))
            .collect(),
    ];
    let mut names = vec!["reference".to_string()];
    for m in &plan.methods {
        let mut row = Vec::new();
        for fault in &plan.faults {
            match pick(m, fault) {
                Some(r) => {
                    let out = super::metrics::read_outputs(&r.dir, f..f + 1)?;
                    row.push(crop(&out.rgb[0], size));
                }
                None => row.push(blank.clone()),
            }
        }
        rows.push(row);
        names.push(m.label().to_uppercase());
    }
    let mut lines = Vec::new();
    let mut cw = 0;
    for row in &rows {
        let cells: Vec<&[[f32; 3]]> = row.iter().map(|c| c.as_slice()).collect();
        let (w, h, img) = strip(&cells, csize, czoom, 6);
        cw = w;
        lines.push((h, img));
    }
    let total_h: u32 = lines.iter().map(|l| l.0).sum::<u32>() + 6 * (lines.len() as u32 - 1);
    let mut img = vec![255u8; (cw * total_h * 3) as usize];
    let mut y0 = 0;
    for (h, line) in &lines {
        let at = (y0 * cw * 3) as usize;
        img[at..at + line.len()].copy_from_slice(line);
        y0 += h + 6;
    }
    gridlight_frames::write_png(&dir.join("crops.png"), (cw, total_h), &img)
        .map_err(ExperimentError::Invalid)?;
    Ok((
        picks.iter().map(|&p| b.frames.start + p as u32).collect(),
        names,
    ))
}

fn speed_accuracy<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    series: &[Series],
    title: &str,
    x_desc: &str,
) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    let pts = series.iter().flat_map(|s| s.points.iter().copied());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, 0.0f64, f64::MAX, 0.0f64);
    for (t, e) in pts.filter(|p| p.0 > 0.0 && p.1 > 0.0) {
        x0 = x0.min(t);
        x1 = x1.max(t);
        y0 = y0.min(e);
        y1 = y1.max(e);
    }
    if x1 <= 0.0 {
        return Ok(());
    }
    let mut chart = ChartBuilder::on(&root)
        .caption(title, (SANS, 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(
            (x0 * 0.8..x1 * 1.25).log_scale(),
            (y0 * 0.7..y1 * 1.4).log_scale(),
        )?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc("RMSE")
        .x_label_formatter(&num)
        .y_label_formatter(&num)
        .label_style((SANS, 13))
        .light_line_style(BLACK.mix(0.05))
        .draw()?;
    for s in series {
        let c = s.colour;
        chart
            .draw_series(LineSeries::new(s.points.iter().copied(), c.stroke_width(2)))?
            .label(s.label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
        chart.draw_series(s.points.iter().map(|&p| Circle::new(p, 2, c.filled())))?;
    }
    // The ideal: error ∝ 1/√t through the lowest final point.
    if let Some(best) = series
        .iter()
        .filter_map(|s| s.points.last().copied())
        .min_by(|a, b| a.1.total_cmp(&b.1))
    {
        let k = best.1 * best.0.sqrt();
        let line: Vec<(f64, f64)> = (0..=32)
            .map(|i| x0 * 0.8 * ((x1 * 1.25) / (x0 * 0.8)).powf(i as f64 / 32.0))
            .map(|t| (t, k / t.sqrt()))
            .filter(|p| p.1 >= y0 * 0.7 && p.1 <= y1 * 1.4)
            .collect();
        chart
            .draw_series(DashedLineSeries::new(line, 6, 4, BLACK.stroke_width(1)))?
            .label("ideal 1/√t")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], BLACK));
    }
    legend(&mut chart)
}

/// An RMSE-against-time chart as `<stem>.svg` and `<stem>.png`.
pub fn speed_accuracy_chart(
    dir: &Path,
    stem: &str,
    series: &[Series],
    title: &str,
    x_desc: &str,
) -> Result<(), ExperimentError> {
    both(
        dir,
        stem,
        (960, 600),
        |a| speed_accuracy(a, series, title, x_desc),
        |a| speed_accuracy(a, series, title, x_desc),
    )
}

/// Where an adaptive run put its samples: frame `frame` of the reference (tone-mapped) beside the run's
/// spp in that frame (the heat scale from the frame's least to its most), each pixel 4×4, written to
/// `path` as PNG. Returns the frame's (min, max) spp.
pub fn spp_map(
    path: &Path,
    (width, height): (u32, u32),
    reference: &[[f32; 3]],
    spp: &[u32],
) -> Result<(u32, u32), ExperimentError> {
    const ZOOM: u32 = 4;
    const GAP: u32 = 4;
    let (lo, hi) = (
        spp.iter().copied().min().unwrap_or(0),
        spp.iter().copied().max().unwrap_or(0),
    );
    let (w, h) = (2 * width * ZOOM + GAP, height * ZOOM);
    let mut img = vec![255u8; (w * h * 3) as usize];
    for y in 0..h {
        for x in 0..w {
            let (side, px) = if x < width * ZOOM {
                (0, x)
            } else if x >= width * ZOOM + GAP {
                (1, x - width * ZOOM - GAP)
            } else {
                continue;
            };
            let i = ((y / ZOOM) * width + px / ZOOM) as usize;
            let rgb = if side == 0 {
                reference[i].map(gridlight_frames::tonemap)
            } else {
                let t = (spp[i] - lo) as f64 / (hi - lo).max(1) as f64;
                let c = heat(t);
                [c.0, c.1, c.2]
            };
            let o = ((y * w + x) * 3) as usize;
            img[o..o + 3].copy_from_slice(&rgb);
        }
    }
    gridlight_frames::write_png(path, (w, h), &img).map_err(ExperimentError::Invalid)?;
    Ok((lo, hi))
}

/// Writes `rmse_per_frame`, `count_vs_spp`, `speed_accuracy` (and the stress versions) as SVG + PNG.
pub fn write_all(
    plan: &Plan,
    _reference: &Reference,
    runs: &[RunResult],
    stress: &[RunResult],
) -> Result<(), ExperimentError> {
    let dir = &plan.args.out;
    let first = plan.base.settings.frames.start;
    let clock = match plan.args.clock {
        super::ClockKind::Virtual => "virtual seconds (simulated grid)",
        super::ClockKind::Wall => "seconds (wall clock)",
    };
    if runs.is_empty() {
        return Ok(());
    }
    // The charts show the first reconstruction's runs (another changes only the unsampled pixels).
    let main: Vec<RunResult> = runs
        .iter()
        .filter(|r| r.reconstruction() == Some(plan.reconstructions[0]))
        .cloned()
        .collect();
    let g = groups(&main);
    both(
        dir,
        "rmse_per_frame",
        (960, 540),
        |a| rmse_per_frame(a, &g, first, "RMSE per frame (Fig 4)"),
        |a| rmse_per_frame(a, &g, first, "RMSE per frame (Fig 4)"),
    )?;
    let pooled: Vec<RunResult> = g.iter().map(pooled_hist).collect();
    let cols = plan.faults.len().clamp(1, 4);
    let rows = pooled.len().div_ceil(cols);
    let size = (300 * cols as u32, 40 + 240 * rows as u32);
    both(
        dir,
        "count_vs_spp",
        size,
        |a| count_vs_spp(a, &pooled, first, cols),
        |a| count_vs_spp(a, &pooled, first, cols),
    )?;
    speed_accuracy_chart(
        dir,
        "speed_accuracy",
        &series_of(&g),
        "RMSE of the whole animation against time",
        clock,
    )?;
    if !stress.is_empty() {
        let s = groups(stress);
        both(
            dir,
            "stress_rmse_per_frame",
            (960, 540),
            |a| rmse_per_frame(a, &s, first, "RMSE per frame under stress"),
            |a| rmse_per_frame(a, &s, first, "RMSE per frame under stress"),
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::{RunResult, groups, pooled_hist};
    use gridlight_master::keys::Method;

    /// Seeds of one configuration chart as one: grouped by everything but the seed, their Fig 6
    /// histograms summed frame by frame (every pixel of every seed counted once).
    #[test]
    fn seeds_of_a_configuration_are_pooled() {
        let run = |method: Method, seed: u32, hist: Vec<Vec<u64>>| RunResult {
            method,
            seed,
            scenario: crate::TABLE2.into(),
            spp_hist: hist,
            ..RunResult::default()
        };
        let runs = vec![
            run(Method::Mqs, 1, vec![vec![0, 4], vec![1, 3]]),
            run(Method::Etpf, 1, vec![vec![4], vec![4]]),
            run(Method::Mqs, 2, vec![vec![0, 2, 2], vec![4]]),
        ];
        let g = groups(&runs);
        assert_eq!(g.len(), 2);
        assert_eq!(g[0].iter().map(|r| r.seed).collect::<Vec<_>>(), vec![1, 2]);
        let h = pooled_hist(&g[0]).spp_hist;
        assert_eq!(h, vec![vec![0, 6, 2], vec![5, 3, 0]]);
        assert!(h.iter().all(|f| f.iter().sum::<u64>() == 8));
    }

    #[test]
    fn axis_numbers_have_three_significant_digits() {
        assert_eq!(super::num(&0.30000000000000004), "0.3");
        assert_eq!(super::num(&0.012345), "0.0123");
        assert_eq!(super::num(&1234.6), "1235");
        assert_eq!(super::num(&2.0), "2");
        assert_eq!(super::num(&0.0), "0");
    }

    #[test]
    fn the_heat_scale_runs_from_dark_to_bright() {
        let lum = |c: plotters::style::RGBColor| c.0 as u32 + c.1 as u32 + c.2 as u32;
        let mut last = 0;
        for i in 0..=10 {
            let l = lum(super::heat(i as f64 / 10.0));
            assert!(l >= last, "luminance falls at {i}");
            last = l;
        }
        assert_eq!(super::heat(-1.0), super::heat(0.0));
        assert_eq!(super::heat(2.0), super::heat(1.0));
    }
}
