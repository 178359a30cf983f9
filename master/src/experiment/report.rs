//! Tables (`table2.json/.md/.csv`, `stress.json/.md`), every run's measurements (`results.json`), and
//! `report.md` with the paper's findings checked against this run's numbers.

use std::fmt::Write as _;
use std::path::Path;

use serde::Serialize;

use super::metrics::mean_std;
use super::reference::Reference;
use super::{ClockKind, ExperimentError, Plan, RunResult};

/// A row of the paper's Table 2.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Table2Row {
    pub method: String,
    pub faults: String,
    pub avg_rmse: f64,
    pub min_spp: u32,
    pub mean_spp: f64,
    pub max_spp: u32,
}

/// A row of the stability table.
#[derive(Clone, Debug, Serialize)]
pub struct StressRow {
    pub scenario: String,
    pub what: String,
    pub method: String,
    pub faults: String,
    pub deadline_s: f64,
    pub avg_rmse: f64,
    pub worst_frame_rmse: f64,
    pub mean_spp: f64,
    /// Spread of the frames' mean spp.
    pub frame_spp_min: f64,
    pub frame_spp_max: f64,
    pub frame_spp_std: f64,
    pub frames_without_samples: usize,
    pub reconstructed_pixels: u64,
    pub overshoot_s: f64,
    pub finish_s: f64,
    pub samples_accepted: u64,
    pub samples_rejected: u64,
    pub samples_lost: u64,
    pub samples_conserved: bool,
    pub within_passes: bool,
}

fn write(path: &Path, text: &str) -> Result<(), ExperimentError> {
    std::fs::write(path, text).map_err(|e| ExperimentError::io(path, e))
}

fn json(v: &impl Serialize) -> String {
    serde_json::to_string_pretty(v).expect("serialises") + "\n"
}

pub fn table2(runs: &[RunResult]) -> Vec<Table2Row> {
    runs.iter()
        .map(|r| Table2Row {
            method: r.method.clone(),
            faults: r.faults.clone(),
            avg_rmse: r.avg_rmse,
            min_spp: r.min_spp,
            mean_spp: r.mean_spp,
            max_spp: r.max_spp,
        })
        .collect()
}

fn stress_rows(plan: &Plan, runs: &[RunResult]) -> Vec<StressRow> {
    let what: std::collections::HashMap<String, String> = plan
        .stress_scenarios()
        .into_iter()
        .map(|s| (s.name, s.what))
        .collect();
    runs.iter()
        .map(|r| {
            let (_, std) = mean_std(&r.frame_mean_spp);
            StressRow {
                scenario: r.scenario.clone(),
                what: what.get(&r.scenario).cloned().unwrap_or_default(),
                method: r.method.clone(),
                faults: r.faults.clone(),
                deadline_s: r.deadline_s,
                avg_rmse: r.avg_rmse,
                worst_frame_rmse: r.frame_rmse.iter().copied().fold(0.0, f64::max),
                mean_spp: r.mean_spp,
                frame_spp_min: r.frame_mean_spp.iter().copied().fold(f64::MAX, f64::min),
                frame_spp_max: r.frame_mean_spp.iter().copied().fold(0.0, f64::max),
                frame_spp_std: std,
                frames_without_samples: r.frame_mean_spp.iter().filter(|&&s| s == 0.0).count(),
                reconstructed_pixels: r.summary.reconstructed_pixels,
                overshoot_s: r.summary.overshoot_s,
                finish_s: r.summary.finish_s,
                samples_accepted: r.summary.samples_accepted,
                samples_rejected: r.summary.samples_rejected,
                samples_lost: r.summary.samples_lost,
                samples_conserved: r.samples_conserved,
                within_passes: r.within_passes,
            }
        })
        .collect()
}

fn find<'a>(runs: &'a [RunResult], m: &str, f: &str) -> Option<&'a RunResult> {
    runs.iter().find(|r| r.method == m && r.faults == f)
}

/// Spread of the pixels' spp: coefficient of variation over every pixel.
fn pixel_cv(r: &RunResult) -> f64 {
    let (mut n, mut s, mut s2) = (0f64, 0f64, 0f64);
    for h in &r.spp_hist {
        for (spp, &c) in h.iter().enumerate() {
            n += c as f64;
            s += c as f64 * spp as f64;
            s2 += c as f64 * (spp as f64).powi(2);
        }
    }
    let m = s / n.max(1.0);
    (s2 / n.max(1.0) - m * m).max(0.0).sqrt() / m.max(1e-12)
}

/// Mean spp of the frames rendered in the first half of the animation over the second half's.
fn halves_ratio(r: &RunResult) -> f64 {
    let n = r.frame_mean_spp.len();
    let (a, b) = r.frame_mean_spp.split_at(n / 2);
    let m = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    m(a) / m(b).max(1e-12)
}

/// The whole-animation RMSE a run had when its mean spp was `spp`, interpolated log–log along its
/// snapshots (its spp grows in proportion to time: a busy grid without faults).
fn rmse_at_spp(r: &RunResult, spp: f64) -> Option<f64> {
    let t_end = r.curve.last()?.0;
    let at = |t: f64| r.mean_spp * t / t_end;
    let pts: Vec<(f64, f64)> = r.curve.iter().map(|&(t, e)| (at(t).ln(), e.ln())).collect();
    let x = spp.ln();
    pts.windows(2)
        .find(|w| w[0].0 <= x && x <= w[1].0)
        .map(|w| {
            let f = (x - w[0].0) / (w[1].0 - w[0].0).max(1e-12);
            (w[0].1 + f * (w[1].1 - w[0].1)).exp()
        })
}

/// The paper's claims, each with this run's numbers and whether it holds. `cost_ratio`: the
/// costliest frame's work over the cheapest's, from the reference.
pub fn findings(runs: &[RunResult], cost_ratio: f64) -> Vec<(String, Option<bool>, String)> {
    let mut v = Vec::new();
    let pair =
        |a: (&str, &str), b: (&str, &str)| Some((find(runs, a.0, a.1)?, find(runs, b.0, b.1)?));
    if let Some((m, e)) = pair(("mqs", "nf"), ("etpf", "nf")) {
        let q = m.avg_rmse / e.avg_rmse;
        let worst = |r: &RunResult| r.frame_rmse.iter().copied().fold(0.0, f64::max);
        if cost_ratio < 1.5 {
            v.push((
                "MQS-NF ≈ ETPF-NF where the per-frame cost is constant".into(),
                Some((0.9..=1.1).contains(&q)),
                format!(
                    "MQS-NF / ETPF-NF = {q:.3} (≈: within 10 %; frame costs vary {cost_ratio:.2}×)"
                ),
            ));
        } else {
            v.push((
                "MQS-NF below ETPF-NF where the per-frame cost varies".into(),
                Some(q < 0.95),
                format!(
                    "frame costs vary {cost_ratio:.2}×: MQS-NF / ETPF-NF = {q:.3} on the average, worst frame {:.5} against {:.5}; ETPF's frames got {:.0}–{:.0} spp, MQS's {:.0}",
                    worst(m),
                    worst(e),
                    e.frame_mean_spp.iter().copied().fold(f64::MAX, f64::min),
                    e.frame_mean_spp.iter().copied().fold(0.0, f64::max),
                    m.mean_spp
                ),
            ));
        }
    }
    if let Some((m, e)) = pair(("mqs", "tf50"), ("etpf", "tf50")) {
        let q = m.avg_rmse / e.avg_rmse;
        v.push((
            "MQS-TF50 at least 10 % below ETPF-TF50".into(),
            Some(q <= 0.9),
            format!("MQS-TF50 / ETPF-TF50 = {q:.3}"),
        ));
    }
    if let Some((t, r)) = pair(("mqs", "tf50"), ("mqs", "rf50")) {
        let q = t.avg_rmse / r.avg_rmse;
        v.push((
            "MQS-TF50 ≈ MQS-RF50".into(),
            Some((0.9..=1.1).contains(&q)),
            format!("MQS-TF50 / MQS-RF50 = {q:.3} (≈: within 10 %)"),
        ));
    }
    for m in ["mqs", "etpf"] {
        let seq: Vec<&RunResult> = ["nf", "rf25", "rf50"]
            .iter()
            .filter_map(|f| find(runs, m, f))
            .collect();
        if seq.len() == 3 {
            let rises = seq.windows(2).all(|w| w[1].avg_rmse > w[0].avg_rmse);
            v.push((
                format!("{} RMSE rises with the fault rate", m.to_uppercase()),
                Some(rises),
                format!(
                    "NF {:.5} → RF25 {:.5} → RF50 {:.5}",
                    seq[0].avg_rmse, seq[1].avg_rmse, seq[2].avg_rmse
                ),
            ));
        }
    }
    // Sample loss alone would cost RF50 about √2; the rest is the per-pixel sequence losing its
    // stratification (see the README's notes on holes).
    if let Some(nf) = find(runs, "mqs", "nf") {
        for f in ["rf25", "rf50", "tf50"] {
            let Some(r) = find(runs, "mqs", f) else {
                continue;
            };
            if let Some(at) = rmse_at_spp(nf, r.mean_spp) {
                let q = r.rmse_all / at;
                v.push((
                    format!("MQS-{} costs only its lost samples", f.to_uppercase()),
                    Some(q <= 1.15),
                    format!(
                        "at {:.1} mean spp its RMSE is {:.5}; MQS-NF had {at:.5} when it reached the same spp: ×{q:.2}",
                        r.mean_spp, r.rmse_all
                    ),
                ));
            }
        }
    }
    if let Some(m) = find(runs, "mqs", "nf") {
        let cv = pixel_cv(m);
        v.push((
            "MQS's spp plane is flat under NF".into(),
            Some(cv < 0.1),
            format!(
                "pixel spp {}..{} (mean {:.1}), coefficient of variation {cv:.3} (flat: < 0.1)",
                m.min_spp, m.max_spp, m.mean_spp
            ),
        ));
    }
    if let (Some(m), Some(n)) = (find(runs, "mqs", "rf50"), find(runs, "mqs", "nf")) {
        let cv = pixel_cv(m);
        v.push((
            "MQS's spp plane is Gaussian-like under RF".into(),
            Some(cv > pixel_cv(n)),
            format!(
                "RF50: pixel spp {}..{} around {:.1}, coefficient of variation {cv:.3} (NF {:.3}): one mode, wider",
                m.min_spp,
                m.max_spp,
                m.mean_spp,
                pixel_cv(n)
            ),
        ));
    }
    if let Some(e) = find(runs, "etpf", "tf50") {
        let q = halves_ratio(e);
        v.push((
            "ETPF's spp shows two lobes under TF50".into(),
            Some(q > 1.5),
            format!(
                "mean spp of the first half of the frames / the second half = {q:.2} (two lobes: > 1.5)"
            ),
        ));
    }
    v
}

fn md_table2(rows: &[Table2Row]) -> String {
    let mut s = String::from(
        "| method | faults | avg RMSE | min spp | mean spp | max spp |\n|---|---|---:|---:|---:|---:|\n",
    );
    for r in rows {
        let _ = writeln!(
            s,
            "| {} | {} | {:.5} | {} | {:.1} | {} |",
            r.method.to_uppercase(),
            r.faults.to_uppercase(),
            r.avg_rmse,
            r.min_spp,
            r.mean_spp,
            r.max_spp
        );
    }
    s
}

fn md_stress(rows: &[StressRow]) -> String {
    let mut s = String::from(
        "| scenario | method | avg RMSE | worst frame | frame spp min–max (std) | empty frames | overshoot s | samples ok |\n|---|---|---:|---:|---|---:|---:|---|\n",
    );
    for r in rows {
        let _ = writeln!(
            s,
            "| {} | {} | {:.5} | {:.5} | {:.1}–{:.1} ({:.1}) | {} | {:+.3} | {} |",
            r.scenario,
            r.method.to_uppercase(),
            r.avg_rmse,
            r.worst_frame_rmse,
            r.frame_spp_min,
            r.frame_spp_max,
            r.frame_spp_std,
            r.frames_without_samples,
            r.overshoot_s,
            if r.samples_conserved && r.within_passes {
                "yes"
            } else {
                "NO"
            }
        );
    }
    s
}

pub fn write_all(
    plan: &Plan,
    reference: &Reference,
    runs: &[RunResult],
    stress: &[RunResult],
    versus: &[super::renderers::Comparison],
) -> Result<(), ExperimentError> {
    let dir = &plan.args.out;
    let rows = table2(runs);
    write(&dir.join("table2.json"), &json(&rows))?;
    write(&dir.join("table2.md"), &md_table2(&rows))?;
    let mut csv = String::from("method,faults,avg_rmse,min_spp,mean_spp,max_spp\n");
    for r in &rows {
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{}",
            r.method, r.faults, r.avg_rmse, r.min_spp, r.mean_spp, r.max_spp
        );
    }
    write(&dir.join("table2.csv"), &csv)?;
    write(
        &dir.join("results.json"),
        &json(&serde_json::json!({ "table2": runs, "stress": stress })),
    )?;
    let srows = stress_rows(plan, stress);
    if !stress.is_empty() {
        write(&dir.join("stress.json"), &json(&srows))?;
        let mut md = String::new();
        for sc in plan.stress_scenarios() {
            let _ = writeln!(md, "- **{}**: {}", sc.name, sc.what);
        }
        write(&dir.join("stress.md"), &(md + "\n" + &md_stress(&srows)))?;
    }

    let b = &plan.base;
    let cost = reference.stats.frame_cost();
    let (cmin, cmax) = cost
        .iter()
        .fold((f64::MAX, 0.0f64), |(a, b), &c| (a.min(c), b.max(c)));
    let mut r = String::new();
    let _ = writeln!(r, "# gridlight experiment\n");
    let _ = writeln!(r, "Regenerate with:\n\n```\n{}\n```\n", plan.command);
    let _ = writeln!(r, "## Settings\n");
    let _ = writeln!(
        r,
        "- scene `{}`, frames {}..{} ({} frames), {}×{}, max depth {}, materials {}, environment {:?}{}",
        b.scene,
        b.frames.start,
        b.frames.end,
        b.frames.len(),
        b.width,
        b.height,
        b.max_depth,
        b.materials,
        b.env,
        if b.camera_path.is_empty() {
            String::new()
        } else {
            format!(", camera path `{}`", b.camera_path)
        }
    );
    let _ = writeln!(
        r,
        "- reference: {} spp (seed {}, independent of the runs' seed {}), rendered by the same renderer in {:.1} s on {} ({:.2} M rays/s, {:.0} k samples/s){}",
        reference.spp,
        reference.seed,
        b.seed,
        reference.stats.seconds,
        reference.stats.adapter,
        reference.stats.rays_per_second() / 1e6,
        reference.stats.samples_per_second() / 1e3,
        if reference.cached {
            "; taken from the cache"
        } else {
            ""
        }
    );
    let _ = writeln!(
        r,
        "- per-frame cost (rays per frame over the mean, from the reference): {cmin:.2}–{cmax:.2}, max/min = {:.2}",
        cmax / cmin.max(1e-12)
    );
    let deadline = runs.first().map_or(0.0, |r| r.deadline_s);
    let _ = writeln!(
        r,
        "- deadline {} = {deadline:.2} s; {} workers{}; clock: {}",
        plan.args.deadline,
        plan.speeds.len(),
        if plan.speeds.iter().any(|&s| s != 1.0) {
            format!(" of speeds {:?}", plan.speeds)
        } else {
            String::new()
        },
        match plan.args.clock {
            ClockKind::Virtual =>
                "virtual (a simulated grid: each job takes its measured rays over the worker's speed, \
                 1 = the reference worker's rays/s; same seed and reference → the same tables)",
            ClockKind::Wall => "wall (real local worker processes)",
        }
    );
    let _ = writeln!(
        r,
        "- RMSE: per frame over pixels and R, G, B of the reconstructed output against the reference; avg = mean over frames\n"
    );
    let _ = writeln!(r, "## Table 2\n\n{}", md_table2(&rows));
    let _ = writeln!(r, "## Findings\n");
    for (claim, holds, numbers) in findings(runs, cmax / cmin.max(1e-12)) {
        let mark = match holds {
            Some(true) => "holds",
            Some(false) => "**does not hold**",
            None => "n/a",
        };
        let _ = writeln!(r, "- {claim}: {mark} — {numbers}");
    }
    let _ = writeln!(
        r,
        "\n## Figures\n\n- RMSE per frame (Fig 4): ![](rmse_per_frame.png)\n- Pixels per frame and spp (Fig 6): ![](count_vs_spp.png)\n- RMSE against time, log–log, with the ideal 1/√t: ![](speed_accuracy.png)\n"
    );
    if !stress.is_empty() {
        let _ = writeln!(r, "## Stability (`--stress`)\n");
        for sc in plan.stress_scenarios() {
            let _ = writeln!(r, "- **{}**: {}", sc.name, sc.what);
        }
        let _ = writeln!(r, "\n{}", md_stress(&srows));
        let _ = writeln!(r, "![](stress_rmse_per_frame.png)\n");
    }
    if !versus.is_empty() {
        let _ = writeln!(
            r,
            "## The renderer alone: gridlight against Mitsuba 3\n\nSame scene, camera, resolution, depth and (Lambert) materials as `../shared/reference`; both measured against its high-spp Mitsuba reference. Times are render times on this machine (gridlight: `render --stats`, without scene load and pipeline build; Mitsuba: render.py's render time, without scene build, with its kernel compilation).\n"
        );
        for c in versus {
            let _ = writeln!(
                r,
                "### {}\n\n![](renderer_speed_accuracy_{}.png)\n\n| spp | gridlight s | gridlight RMSE | Mitsuba s | Mitsuba RMSE |\n|---:|---:|---:|---:|---:|",
                c.case, c.case
            );
            for (g, m) in c.gridlight.iter().zip(&c.mitsuba) {
                let _ = writeln!(
                    r,
                    "| {} | {:.2} | {:.4} | {:.2} | {:.4} |",
                    g.spp, g.seconds, g.rmse, m.seconds, m.rmse
                );
            }
            let _ = writeln!(r, "\ngridlight on {}.\n", c.gridlight_adapter);
        }
    }
    let _ = writeln!(r, "## Runs\n");
    for x in runs.iter().chain(stress) {
        let _ = writeln!(
            r,
            "- `{}`: {} — samples accepted {} / rejected {} / lost {}, {} passes, outputs {:+.3} s from the deadline, {:.0} s of wall time",
            x.dir.strip_prefix(dir).unwrap_or(&x.dir).display(),
            if x.samples_conserved && x.within_passes {
                "spp sum = samples accepted, no pixel above the passes handed out"
            } else {
                "**sample accounting broken**"
            },
            x.summary.samples_accepted,
            x.summary.samples_rejected,
            x.summary.samples_lost,
            x.summary.passes,
            x.summary.overshoot_s,
            x.wall_seconds
        );
    }
    write(&dir.join("report.md"), &r)
}
