//! Tables (`table2.json/.md/.csv`, `stress.json/.md`), every run's measurements (`results.json`), and
//! `report.md` with the paper's findings checked against this run's numbers.

use gridlight_proto::settings::camera_path_text;
use std::fmt::Write as _;
use std::path::Path;

use serde::Serialize;

use super::metrics::mean_std;
use super::reference::Reference;
use super::{ClockKind, ExperimentError, Plan, RunResult};

/// A row of the paper's Table 2, with what tells a fault's cost apart from its lost samples.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Table2Row {
    pub method: String,
    pub faults: String,
    pub sampler: String,
    pub reconstruction: String,
    pub avg_rmse: f64,
    /// The RMSE of the run's worst frame.
    pub worst_frame_rmse: f64,
    /// Relative MSE over every pixel of every frame (error² over brightness²).
    pub rel_mse: f64,
    pub min_spp: u32,
    pub mean_spp: f64,
    pub max_spp: u32,
    /// The run's whole-animation RMSE over the one its method's NF run had at the same mean spp
    /// (1 for NF itself; `None` without an NF run to compare with, or outside its snapshots).
    pub loss_factor: Option<f64>,
    /// Results the run's workers returned or lost (accepted + rejected + lost).
    pub jobs: u64,
    /// Rejected results over returned ones.
    pub rejected_fraction: f64,
    /// Why the run is left out of the findings: its realised rejected fraction lies outside the 99 %
    /// binomial band of its fault model's rate.
    pub flagged: Option<String>,
}

/// z of the two-sided 99 % normal band.
const Z99: f64 = 2.5758;

/// The realised rejected count against the 99 % band of the fault model's: each returned result is a
/// Bernoulli trial at the model's rate when it came back (TF50's second half holds more, smaller
/// jobs than its first), so the count has mean Σp and variance Σp(1 − p) (`expected`, `variance`;
/// a summary without them: the model's mean rate over the deadline for every result).
fn binomial_flag(
    faults: &str,
    rejected: u64,
    returned: u64,
    (expected, variance): (f64, f64),
) -> Option<String> {
    let (mean, var) = if expected > 0.0 || variance > 0.0 {
        (expected, variance)
    } else {
        let p = gridlight_master::fault::FaultModel::parse(faults)
            .ok()?
            .mean_rate();
        (p * returned as f64, p * (1.0 - p) * returned as f64)
    };
    let n = returned.max(1) as f64;
    // The count is an integer: half a result either side of the band is still inside it.
    let half = Z99 * var.sqrt() + 0.5;
    ((rejected as f64 - mean).abs() > half).then(|| {
        format!(
            "{rejected} of {returned} results rejected = {:.1} %, outside the 99 % band {:.1}–{:.1} % of the fault model's {:.1} % at the times they came back",
            100.0 * rejected as f64 / n,
            100.0 * ((mean - half) / n).max(0.0),
            100.0 * ((mean + half) / n).min(1.0),
            100.0 * mean / n
        )
    })
}

/// The pooled RMSE `run`'s method had without faults at mean spp `spp`. MQS's NF snapshots are whole
/// animations at a uniform spp, so its curve answers directly; ETPF's hold finished and empty frames,
/// so its NF run's end point is carried along the MQS-NF curve's shape (or 1/√spp without one).
fn nf_rmse_at(runs: &[RunResult], run: &RunResult, spp: f64) -> Option<f64> {
    let same = |m: &str| {
        runs.iter().find(|r| {
            r.method == m
                && r.faults == "nf"
                && r.sampler == run.sampler
                && r.summary.reconstruction == run.summary.reconstruction
        })
    };
    let nf = same(&run.method)?;
    // MQS's and AMQS's snapshots are whole animations (AMQS's at uneven spp, but its NF curve is
    // what its samples buy at each mean spp).
    if run.method == "mqs" || run.method == "amqs" {
        return rmse_at_spp(nf, spp).or_else(|| (spp == nf.mean_spp).then_some(nf.rmse_all));
    }
    match same("mqs") {
        Some(m) => Some(nf.rmse_all * rmse_at_spp(m, spp)? / rmse_at_spp(m, nf.mean_spp)?),
        None => Some(nf.rmse_all * (nf.mean_spp / spp.max(1e-12)).sqrt()),
    }
}

fn loss_factor(runs: &[RunResult], r: &RunResult) -> Option<f64> {
    if r.faults == "nf" {
        return Some(1.0);
    }
    Some(r.rmse_all / nf_rmse_at(runs, r, r.mean_spp)?)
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

fn worst_frame(r: &RunResult) -> f64 {
    r.frame_rmse.iter().copied().fold(0.0, f64::max)
}

pub fn table2(runs: &[RunResult]) -> Vec<Table2Row> {
    runs.iter()
        .map(|r| {
            let s = &r.summary;
            let returned = s.accounting.jobs_accepted + s.accounting.jobs_rejected;
            Table2Row {
                method: r.method.clone(),
                faults: r.faults.clone(),
                sampler: r.sampler.clone(),
                reconstruction: s.reconstruction.clone(),
                avg_rmse: r.avg_rmse,
                worst_frame_rmse: worst_frame(r),
                rel_mse: r.rel_mse,
                min_spp: r.min_spp,
                mean_spp: r.mean_spp,
                max_spp: r.max_spp,
                loss_factor: loss_factor(runs, r),
                jobs: returned + s.accounting.jobs_lost,
                rejected_fraction: s.accounting.jobs_rejected as f64 / returned.max(1) as f64,
                flagged: binomial_flag(
                    &r.faults,
                    s.accounting.jobs_rejected,
                    returned,
                    (
                        s.accounting.rejections_expected,
                        s.accounting.rejections_variance,
                    ),
                ),
            }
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
                samples_accepted: r.summary.accounting.samples_accepted,
                samples_rejected: r.summary.accounting.samples_rejected,
                samples_lost: r.summary.accounting.samples_lost,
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
/// snapshots (a run from before `curve_spp`: its spp taken to grow in proportion to time).
fn rmse_at_spp(r: &RunResult, spp: f64) -> Option<f64> {
    let t_end = r.curve.last()?.0;
    // The snapshots' own mean spp where recorded: results still queued for the store at a snapshot
    // (a virtual grid outruns its ingestion) are not in it yet, so spp ∝ t would place each snapshot
    // at more samples than it held.
    let measured = r.curve_spp.len() == r.curve.len();
    let mut pts: Vec<(f64, f64)> = r
        .curve
        .iter()
        .enumerate()
        .filter(|&(i, _)| !measured || r.curve_spp[i] > 0.0)
        .map(|(i, &(t, e))| {
            let spp = if measured {
                r.curve_spp[i]
            } else {
                r.mean_spp * t / t_end
            };
            (spp.ln(), e.ln())
        })
        .collect();
    // Even the last snapshot, at the deadline, may precede results still queued: the written outputs
    // are the run's end point.
    if measured && r.rmse_all > 0.0 && pts.last().is_some_and(|l| r.mean_spp.ln() > l.0 + 1e-9) {
        pts.push((r.mean_spp.ln(), r.rmse_all.ln()));
    }
    let x = spp.ln();
    let along = |w: &[(f64, f64)]| {
        let f = (x - w[0].0) / (w[1].0 - w[0].0).max(1e-12);
        (w[0].1 + f * (w[1].1 - w[0].1)).exp()
    };
    if let Some(w) = pts.windows(2).find(|w| w[0].0 <= x && x <= w[1].0) {
        return Some(along(w));
    }
    // A little past either end (another run's mean spp a few % above this one's final): along the
    // end segment's slope, no further than 25 % in spp.
    let reach = 1.25f64.ln();
    let (first, last) = (pts.first()?, pts.last()?);
    if pts.len() >= 2 && x > last.0 && x - last.0 <= reach {
        return Some(along(&pts[pts.len() - 2..]));
    }
    if pts.len() >= 2 && x < first.0 && first.0 - x <= reach {
        return Some(along(&pts[..2]));
    }
    None
}

/// The paper's claims, each with this run's numbers and whether it holds. `cost_ratio`: the
/// costliest frame's work over the cheapest's, from the reference.
pub fn findings(runs: &[RunResult], cost_ratio: f64) -> Vec<(String, Option<bool>, String)> {
    let mut v = Vec::new();
    let pair =
        |a: (&str, &str), b: (&str, &str)| Some((find(runs, a.0, a.1)?, find(runs, b.0, b.1)?));
    for f in ["nf", "rf25", "rf50", "tf50"] {
        let Some((a, m)) = pair(("amqs", f), ("mqs", f)) else {
            continue;
        };
        let q = a.avg_rmse / m.avg_rmse.max(1e-30);
        v.push((
            format!(
                "AMQS-{} at least {:.0} % below MQS-{} (avg RMSE)",
                f.to_uppercase(),
                100.0 * (1.0 - AMQS_GOAL),
                f.to_uppercase()
            ),
            Some(q <= AMQS_GOAL),
            format!(
                "AMQS / MQS = {q:.3} (avg RMSE {:.5} vs {:.5}); worst frame {:.5} vs {:.5} = {:.3}; relative MSE {:.3e} vs {:.3e} = {:.3}; spp {}–{} (mean {:.1}) vs {}–{} (mean {:.1})",
                a.avg_rmse,
                m.avg_rmse,
                worst_frame(a),
                worst_frame(m),
                worst_frame(a) / worst_frame(m).max(1e-30),
                a.rel_mse,
                m.rel_mse,
                a.rel_mse / m.rel_mse.max(1e-30),
                a.min_spp,
                a.max_spp,
                a.mean_spp,
                m.min_spp,
                m.max_spp,
                m.mean_spp,
            ),
        ));
    }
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
    // Whether each fault costs only its samples: `loss_findings`, from the table's loss factors.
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
        // The paper saw a Gaussian-like spread under RF: its rejected samples were gone for good.
        // Re-issued ahead of new work, they keep every pixel within the work in flight of the others.
        let cv = pixel_cv(m);
        let nf_cv = pixel_cv(n);
        v.push((
            "MQS's spp plane stays as flat under RF50 as under NF (the paper's Gaussian-like spread came from work never re-issued)".into(),
            Some(cv <= 1.5 * nf_cv + 0.02),
            format!(
                "RF50: pixel spp {}..{} around {:.1}, coefficient of variation {cv:.3} (NF {nf_cv:.3}; as flat: ≤ 1.5 × NF's + 0.02)",
                m.min_spp, m.max_spp, m.mean_spp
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
        "| method | faults | sampler | reconstruction | avg RMSE | worst frame | rel. MSE | min spp | mean spp | max spp | loss factor | jobs | rejected |\n|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {:.5} | {:.5} | {:.3e} | {} | {:.1} | {} | {} | {} | {:.1} %{} |",
            r.method.to_uppercase(),
            r.faults.to_uppercase(),
            r.sampler,
            r.reconstruction,
            r.avg_rmse,
            r.worst_frame_rmse,
            r.rel_mse,
            r.min_spp,
            r.mean_spp,
            r.max_spp,
            r.loss_factor.map_or("–".into(), |l| format!("{l:.2}")),
            r.jobs,
            100.0 * r.rejected_fraction,
            if r.flagged.is_some() {
                " **flagged**"
            } else {
                ""
            }
        );
    }
    s
}

/// AMQS's goal: avg RMSE at most this times MQS's at the same deadline and faults.
const AMQS_GOAL: f64 = 0.8;

/// "MQS-RF50": how the report names a method and fault model.
fn run_name(method: &str, faults: &str) -> String {
    format!("{}-{}", method.to_uppercase(), faults.to_uppercase())
}

/// One line per fault model run: whether it cost only its lost samples.
fn loss_findings(rows: &[Table2Row]) -> Vec<(String, Option<bool>, String)> {
    rows.iter()
        .filter(|r| r.faults != "nf" && r.flagged.is_none())
        .map(|r| {
            (
                format!(
                    "{} ({}) costs only its lost samples (loss factor ≤ {LOSS_FACTOR_MAX})",
                    run_name(&r.method, &r.faults),
                    r.sampler
                ),
                r.loss_factor.map(|l| l <= LOSS_FACTOR_MAX),
                match r.loss_factor {
                    Some(l) => format!(
                        "pooled RMSE {l:.2}× that of {}-NF at the same mean spp ({:.1})",
                        r.method.to_uppercase(),
                        r.mean_spp
                    ),
                    None => format!(
                        "no {}-NF run whose snapshots reach mean spp {:.1}",
                        r.method.to_uppercase(),
                        r.mean_spp
                    ),
                },
            )
        })
        .collect()
}

/// Where a method and fault model ran with both samplers: the RMSE independent samples had at the
/// same deadline over Owen-Sobol's (no claim of the paper's: a measurement, so no verdict).
fn sampler_findings(runs: &[RunResult]) -> Vec<(String, Option<bool>, String)> {
    runs.iter()
        .filter(|r| r.sampler == "owen-sobol")
        .filter_map(|o| {
            let i = runs.iter().find(|r| {
                r.sampler == "independent" && r.method == o.method && r.faults == o.faults
            })?;
            Some((
                format!(
                    "What Owen-Sobol buys over independent samples, {}",
                    run_name(&o.method, &o.faults)
                ),
                None,
                format!(
                    "avg RMSE {:.5} independent vs {:.5} Owen-Sobol at the same deadline = ×{:.2}",
                    i.avg_rmse,
                    o.avg_rmse,
                    i.avg_rmse / o.avg_rmse.max(1e-30)
                ),
            ))
        })
        .collect()
}

/// A fault costs only its samples when the run's RMSE is within this of NF's at the same spp.
pub const LOSS_FACTOR_MAX: f64 = 1.15;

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
    let mut csv = String::from(
        "method,faults,sampler,reconstruction,avg_rmse,worst_frame_rmse,rel_mse,min_spp,mean_spp,max_spp,loss_factor,jobs,rejected_fraction,flagged\n",
    );
    for r in &rows {
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            r.method,
            r.faults,
            r.sampler,
            r.reconstruction,
            r.avg_rmse,
            r.worst_frame_rmse,
            r.rel_mse,
            r.min_spp,
            r.mean_spp,
            r.max_spp,
            r.loss_factor.map_or(String::new(), |l| l.to_string()),
            r.jobs,
            r.rejected_fraction,
            r.flagged.is_some()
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

    let b = &plan.base.settings;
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
        b.materials.label(),
        b.env,
        if b.camera_path.is_empty() {
            String::new()
        } else {
            format!(", camera path `{}`", camera_path_text(&b.camera_path))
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
        "- sampler{}: {}",
        if plan.samplers.len() > 1 { "s" } else { "" },
        plan.samplers
            .iter()
            .map(|s| match s.as_str() {
                "independent" =>
                    "independent (a hash per sample and dimension: the paper's setting)",
                _ => "owen-sobol (Owen-scrambled Sobol per pixel)",
            })
            .collect::<Vec<_>>()
            .join(", ")
    );
    let _ = writeln!(
        r,
        "- reconstruction of pixels without samples: {} ({})",
        plan.base.reconstruction.label(),
        match plan.base.reconstruction {
            gridlight_master::recon::Reconstruction::Nearest =>
                "the paper's: the nearest sampled pixel of the same frame",
            gridlight_master::recon::Reconstruction::SpatioTemporal =>
                "the same pixel in the previous or next frame where sampled there, else the nearest in the frame",
        }
    );
    let _ = writeln!(
        r,
        "- RMSE: per frame over pixels and R, G, B of the reconstructed output against the reference; avg = mean over frames"
    );
    let _ = writeln!(
        r,
        "- loss factor: the run's RMSE over every pixel of every frame, over the one its method's NF run had at the same mean spp (from the NF run's store snapshots, interpolated log–log; ETPF's NF snapshots hold finished and empty frames, so its NF end point is carried along MQS-NF's curve); 1 = the faults cost only their samples. jobs: results returned or lost; rejected: rejected results over returned ones, flagged when outside the 99 % binomial band of the fault model's rate\n"
    );
    let _ = writeln!(r, "## Table 2\n\n{}", md_table2(&rows));
    let _ = writeln!(r, "## Findings\n");
    // A run whose faults did not happen at their nominal rate says nothing about the model.
    let kept: Vec<RunResult> = runs
        .iter()
        .zip(&rows)
        .filter(|(_, row)| row.flagged.is_none())
        .map(|(x, _)| x.clone())
        .collect();
    for (x, row) in runs.iter().zip(&rows) {
        if let Some(why) = &row.flagged {
            let _ = writeln!(
                r,
                "- {} is left out of the findings: {why}",
                run_name(&x.method, &x.faults)
            );
        }
    }
    let few: Vec<String> = rows
        .iter()
        .filter(|row| row.jobs < 200)
        .map(|row| format!("{} ({})", run_name(&row.method, &row.faults), row.jobs))
        .collect();
    if !few.is_empty() {
        let _ = writeln!(
            r,
            "- fewer than 200 jobs (the volume or the deadline allowed no more): {}",
            few.join(", ")
        );
    }
    // The paper's claims within each sampler's runs; then what each fault cost; then what
    // low-discrepancy sampling buys where both samplers ran.
    let mut all = Vec::new();
    for sampler in &plan.samplers {
        let of: Vec<RunResult> = kept
            .iter()
            .filter(|x| &x.sampler == sampler)
            .cloned()
            .collect();
        for (claim, holds, numbers) in findings(&of, cmax / cmin.max(1e-12)) {
            let claim = if plan.samplers.len() > 1 {
                format!("[{sampler}] {claim}")
            } else {
                claim
            };
            all.push((claim, holds, numbers));
        }
    }
    all.extend(loss_findings(&rows));
    for (claim, holds, numbers) in all {
        let mark = match holds {
            Some(true) => "holds",
            Some(false) => "**does not hold**",
            None => "n/a",
        };
        let _ = writeln!(r, "- {claim}: {mark} — {numbers}");
    }
    for (what, _, numbers) in sampler_findings(&kept) {
        let _ = writeln!(r, "- {what}: {numbers}");
    }
    let _ = writeln!(
        r,
        "\n## Figures\n\n- RMSE per frame (Fig 4): ![](rmse_per_frame.png)\n- Pixels per frame and spp (Fig 6): ![](count_vs_spp.png)\n- RMSE against time, log–log, with the ideal 1/√t: ![](speed_accuracy.png)"
    );
    // Where the adaptive schedule put its samples: its first run (NF where it ran), middle frame.
    let adaptive = runs
        .iter()
        .filter(|x| x.method == "amqs")
        .min_by_key(|x| (x.faults != "nf", x.sampler != "owen-sobol"));
    if let Some(a) = adaptive {
        let f = b.frames.start + b.frames.len() as u32 / 2;
        let out = super::metrics::read_outputs(&a.dir, f..f + 1)?;
        let (lo, hi) = super::plots::spp_map(
            &dir.join("amqs_spp.png"),
            (b.width, b.height),
            &reference.frames[(f - b.frames.start) as usize],
            &out.spp[0],
        )?;
        let _ = writeln!(
            r,
            "- Where {} put its samples, frame {f}: the reference, and the spp of each pixel from {lo} (dark) to {hi} (bright): ![](amqs_spp.png)",
            run_name(&a.method, &a.faults)
        );
    }
    let _ = writeln!(r);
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
            x.summary.accounting.samples_accepted,
            x.summary.accounting.samples_rejected,
            x.summary.accounting.samples_lost,
            x.summary.passes,
            x.summary.overshoot_s,
            x.wall_seconds
        );
    }
    write(&dir.join("report.md"), &r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn realised_rates_outside_the_99_percent_band_are_flagged() {
        // RF50 over 400 results: the band is 50 % ± 6.4 %.
        assert_eq!(binomial_flag("rf50", 200, 400, (0.0, 0.0)), None);
        assert_eq!(binomial_flag("rf50", 225, 400, (0.0, 0.0)), None);
        assert!(binomial_flag("rf50", 230, 400, (0.0, 0.0)).is_some());
        assert!(binomial_flag("rf50", 170, 400, (0.0, 0.0)).is_some());
        // TF50's mean rate is 50 %.
        assert_eq!(binomial_flag("tf50", 205, 400, (0.0, 0.0)), None);
        // The report's example: 67 % of a handful of jobs is inside the band of so few...
        assert_eq!(binomial_flag("rf50", 4, 6, (0.0, 0.0)), None);
        // ...and far outside it over 240.
        assert!(
            binomial_flag("rf50", 161, 240, (0.0, 0.0))
                .unwrap()
                .contains("outside the 99 % band")
        );
        assert_eq!(binomial_flag("nf", 0, 300, (0.0, 0.0)), None);
        // TF50 whose results came back mostly in its second half (rate 75 %): 60 % rejected is what
        // the model predicts there, though outside the band of its 50 % mean rate.
        let (early, late) = (100.0, 300.0);
        let expected = (0.25 * early + 0.75 * late, 0.25 * 0.75 * (early + late));
        assert!(binomial_flag("tf50", 240, 400, (0.0, 0.0)).is_some());
        assert_eq!(binomial_flag("tf50", 250, 400, expected), None);
        assert!(binomial_flag("tf50", 200, 400, expected).is_some());
        assert!(binomial_flag("nf", 1, 300, (0.0, 0.0)).is_some());
    }

    /// A run at uniform spp whose snapshots fall as 1/√spp.
    fn run(method: &str, faults: &str, mean_spp: f64, rmse_all: f64, curve: bool) -> RunResult {
        RunResult {
            method: method.into(),
            faults: faults.into(),
            mean_spp,
            rmse_all,
            curve: if curve {
                (1..=8)
                    .map(|i| (i as f64, rmse_all * (8.0 / i as f64).sqrt()))
                    .collect()
            } else {
                Vec::new()
            },
            ..RunResult::default()
        }
    }

    #[test]
    fn the_loss_factor_compares_with_nf_at_the_same_mean_spp() {
        let runs = vec![
            run("mqs", "nf", 16.0, 0.01, true),
            // Half the samples, √2 the error: exactly what losing the samples costs.
            run("mqs", "rf50", 8.0, 0.01 * 2f64.sqrt(), false),
            // Twice that: the lost samples cost more than their count.
            run(
                "mqs",
                "rf25",
                12.0,
                2.0 * 0.01 * (16.0f64 / 12.0).sqrt(),
                false,
            ),
            // ETPF-NF ends 6 % above MQS-NF's last snapshot: along its end segment.
            run("etpf", "nf", 17.0, 0.012, true),
            run("etpf", "rf50", 8.5, 0.012 * 2f64.sqrt(), false),
        ];
        let rows = table2(&runs);
        let l: Vec<f64> = rows.iter().map(|r| r.loss_factor.unwrap()).collect();
        assert!((l[0] - 1.0).abs() < 1e-12, "{l:?}");
        assert!((l[1] - 1.0).abs() < 1e-9, "{l:?}");
        assert!((l[2] - 2.0).abs() < 1e-9, "{l:?}");
        assert!((l[3] - 1.0).abs() < 1e-12, "{l:?}");
        // ETPF along MQS-NF's curve through ETPF-NF's end point.
        assert!((l[4] - 1.0).abs() < 1e-9, "{l:?}");
        let found = loss_findings(&rows);
        assert_eq!(found.len(), 3);
        assert_eq!(found[0].1, Some(true));
        assert_eq!(found[1].1, Some(false));
        // Without an NF run there is nothing to compare with.
        assert_eq!(table2(&runs[1..2])[0].loss_factor, None);
    }

    #[test]
    fn snapshots_are_placed_at_the_spp_they_held() {
        // The store lags the grid by one sample per pixel at every snapshot before the last.
        let held = |t: f64| if t < 8.0 { 2.0 * t - 1.0 } else { 16.0 };
        let c = 0.04;
        let nf = RunResult {
            method: "mqs".into(),
            faults: "nf".into(),
            mean_spp: 16.0,
            rmse_all: c / 4.0,
            curve: (1..=8)
                .map(|i| (i as f64, c / held(i as f64).sqrt()))
                .collect(),
            curve_spp: (1..=8).map(|i| held(i as f64)).collect(),
            ..RunResult::default()
        };
        let rf = RunResult {
            method: "mqs".into(),
            faults: "rf50".into(),
            mean_spp: 7.0,
            rmse_all: c / 7f64.sqrt(),
            ..RunResult::default()
        };
        let l = table2(&[nf.clone(), rf.clone()])[1].loss_factor.unwrap();
        assert!((l - 1.0).abs() < 1e-9, "{l}");
        // Placed at spp ∝ t instead, the lagging snapshots would make the fault look cheaper.
        let old = RunResult {
            curve_spp: Vec::new(),
            ..nf
        };
        let l = table2(&[old, rf])[1].loss_factor.unwrap();
        assert!(l < 0.97, "{l}");
    }
}
