//! The charts, each as SVG and PNG from one drawing function (plotters, with an embedded font so no
//! system font library is needed).

use std::path::Path;
use std::sync::Once;

use plotters::coord::Shift;
use plotters::prelude::*;

use super::reference::Reference;
use super::{ExperimentError, Plan, RunResult};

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
    let k = match r.faults.as_str() {
        "nf" => 0,
        "rf25" => 1,
        "rf50" => 2,
        "tf50" => 3,
        _ => i % 4,
    };
    let c = match r.method.as_str() {
        "mqs" => MQS[k],
        "amqs" => AMQS[k],
        _ => ETPF[k],
    };
    // Independent samples in a paler shade of the same run's colour.
    if r.sampler == "independent" {
        RGBColor(
            ((c.0 as u16 + 255) / 2) as u8,
            ((c.1 as u16 + 255) / 2) as u8,
            ((c.2 as u16 + 255) / 2) as u8,
        )
    } else {
        c
    }
}

fn label(r: &RunResult) -> String {
    let l = if r.scenario == "table2" {
        format!("{}-{}", r.method.to_uppercase(), r.faults.to_uppercase())
    } else {
        format!("{} {}", r.method.to_uppercase(), r.scenario)
    };
    if r.sampler == "independent" {
        l + " (indep.)"
    } else {
        l
    }
}

fn rmse_per_frame<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    runs: &[RunResult],
    first_frame: u32,
    title: &str,
) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    let frames = runs[0].frame_rmse.len() as u32;
    let ymax = runs
        .iter()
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
    for (i, r) in runs.iter().enumerate() {
        let c = colour(r, i);
        chart
            .draw_series(LineSeries::new(
                r.frame_rmse
                    .iter()
                    .enumerate()
                    .map(|(f, &e)| ((first_frame + f as u32) as f64, e)),
                c.stroke_width(2),
            ))?
            .label(label(r))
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

fn series_of(runs: &[RunResult]) -> Vec<Series> {
    runs.iter()
        .enumerate()
        .map(|(i, r)| Series {
            label: label(r),
            colour: colour(r, i),
            points: r.curve.clone(),
        })
        .collect()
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
    both(
        dir,
        "rmse_per_frame",
        (960, 540),
        |a| rmse_per_frame(a, runs, first, "RMSE per frame (Fig 4)"),
        |a| rmse_per_frame(a, runs, first, "RMSE per frame (Fig 4)"),
    )?;
    let cols = plan.faults.len().clamp(1, 4);
    let rows = runs.len().div_ceil(cols);
    let size = (300 * cols as u32, 40 + 240 * rows as u32);
    both(
        dir,
        "count_vs_spp",
        size,
        |a| count_vs_spp(a, runs, first, cols),
        |a| count_vs_spp(a, runs, first, cols),
    )?;
    speed_accuracy_chart(
        dir,
        "speed_accuracy",
        &series_of(runs),
        "RMSE of the whole animation against time",
        clock,
    )?;
    if !stress.is_empty() {
        both(
            dir,
            "stress_rmse_per_frame",
            (960, 540),
            |a| rmse_per_frame(a, stress, first, "RMSE per frame under stress"),
            |a| rmse_per_frame(a, stress, first, "RMSE per frame under stress"),
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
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
