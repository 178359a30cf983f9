//! Tables (`table2.json/.md/.csv`, `stress.json/.md`), every run's measurements (`results.json`), the
//! paper's findings checked against this run's numbers, pooled over the seeds (`findings.json`), and
//! `report.md` with them and its figures.

use std::fmt::Write as _;
use std::path::Path;

use gridlight_master::fault::FaultModel;
use gridlight_master::keys::{LostWork, Method, Reconstruction};
use gridlight_proto::settings::{Sampler, camera_path_text};
use serde::Serialize;

use super::label::{self, Label as _};
use super::metrics::mean_std;
use super::paper_faults::{NF, RF25, RF50, TF50};
use super::reference::Reference;
use super::{ClockKind, ExperimentError, Plan, RunResult, paper_faults};

/// A row of the paper's Table 2: one configuration over its seeds, with what tells a fault's cost
/// apart from its lost samples. Per-seed values are kept (`avg_rmse`, `loss_factors`) so that anyone
/// can recompute the means and intervals; the other columns are means over the seeds (spp: the
/// smallest minimum and the largest maximum).
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Table2Row {
    #[serde(with = "label::as_label")]
    pub method: Method,
    #[serde(with = "label::as_label")]
    pub faults: FaultModel,
    #[serde(with = "label::as_label")]
    pub sampler: Sampler,
    /// Its runs' (none where their summaries name none).
    #[serde(with = "label::as_label")]
    pub reconstruction: Option<Reconstruction>,
    #[serde(with = "label::as_label")]
    pub lost_work: LostWork,
    pub seeds: Vec<u32>,
    /// Per seed, in the order of `seeds`.
    pub avg_rmse: Vec<f64>,
    pub avg_rmse_mean: f64,
    /// 95 % confidence interval of the mean over seeds (Student's t); `None` with one seed.
    pub avg_rmse_ci95: Option<[f64; 2]>,
    pub mean_spp: f64,
    pub reference_spp: u32,
    /// The RMSE of the run's worst frame.
    pub worst_frame_rmse: f64,
    /// Relative MSE over every pixel of every frame (error² over brightness²).
    pub rel_mse: f64,
    pub min_spp: u32,
    pub max_spp: u32,
    /// The share of the measured MSE that is the reference's own noise.
    pub reference_share: f64,
    /// Per seed: the run's whole-animation RMSE over the one its method's NF run had at the same mean
    /// spp (1 for NF itself; `None` without an NF run to compare with, or outside its snapshots).
    pub loss_factors: Vec<Option<f64>>,
    /// Their mean, where every seed has one.
    pub loss_factor: Option<f64>,
    pub loss_factor_ci95: Option<[f64; 2]>,
    /// Results the run's workers returned or lost (accepted + rejected + lost).
    pub jobs: f64,
    /// Rejected results over returned ones.
    pub rejected_fraction: f64,
    /// The seeds whose run is left out of the findings, and why: its realised rejected fraction lies
    /// outside the 99 % binomial band of its fault model's rate.
    pub flagged: Vec<String>,
}

/// One run's row, before the seeds are pooled.
#[derive(Clone, Debug, PartialEq)]
struct RunRow {
    worst_frame_rmse: f64,
    loss_factor: Option<f64>,
    jobs: u64,
    rejected_fraction: f64,
    flagged: Option<String>,
}

/// z of the two-sided 99 % normal band.
const Z99: f64 = 2.5758;

/// The realised rejected count against the 99 % band of the fault model's: each returned result is a
/// Bernoulli trial at the model's rate when it came back (TF50's second half holds more, smaller
/// jobs than its first), so the count has mean Σp and variance Σp(1 − p) (`expected`, `variance`;
/// a summary without them: the model's mean rate over the deadline for every result).
fn binomial_flag(
    faults: FaultModel,
    rejected: u64,
    returned: u64,
    (expected, variance): (f64, f64),
) -> Option<String> {
    let (mean, var) = if expected > 0.0 || variance > 0.0 {
        (expected, variance)
    } else {
        let p = faults.mean_rate();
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
    let same = |m: Method| {
        runs.iter().find(|r| {
            r.method == m
                && r.faults == NF
                && r.sampler == run.sampler
                && r.seed == run.seed
                && r.lost_work == run.lost_work
                && r.reconstruction() == run.reconstruction()
        })
    };
    let nf = same(run.method)?;
    // MQS's and AMQS's snapshots are whole animations (AMQS's at uneven spp, but its NF curve is
    // what its samples buy at each mean spp).
    if matches!(run.method, Method::Mqs | Method::Amqs) {
        return rmse_at_spp(nf, spp).or_else(|| (spp == nf.mean_spp).then_some(nf.rmse_all));
    }
    match same(Method::Mqs) {
        Some(m) => Some(nf.rmse_all * rmse_at_spp(m, spp)? / rmse_at_spp(m, nf.mean_spp)?),
        None => Some(nf.rmse_all * (nf.mean_spp / spp.max(1e-12)).sqrt()),
    }
}

fn loss_factor(runs: &[RunResult], r: &RunResult) -> Option<f64> {
    if r.faults == NF {
        return Some(1.0);
    }
    Some(r.rmse_all / nf_rmse_at(runs, r, r.mean_spp)?)
}

/// A row of the stability table.
#[derive(Clone, Debug, Serialize)]
pub struct StressRow {
    pub scenario: String,
    pub what: String,
    #[serde(with = "label::as_label")]
    pub method: Method,
    #[serde(with = "label::as_label")]
    pub faults: FaultModel,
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

fn run_row(runs: &[RunResult], r: &RunResult) -> RunRow {
    let s = &r.summary;
    let returned = s.accounting.jobs_accepted + s.accounting.jobs_rejected;
    RunRow {
        worst_frame_rmse: worst_frame(r),
        loss_factor: loss_factor(runs, r),
        jobs: returned + s.accounting.jobs_lost,
        rejected_fraction: s.accounting.jobs_rejected as f64 / returned.max(1) as f64,
        flagged: binomial_flag(
            r.faults,
            s.accounting.jobs_rejected,
            returned,
            (
                s.accounting.rejections_expected,
                s.accounting.rejections_variance,
            ),
        ),
    }
}

/// What makes two runs the same configuration (all but the seed).
fn config(
    r: &RunResult,
) -> (
    Method,
    FaultModel,
    Sampler,
    Option<Reconstruction>,
    LostWork,
) {
    (
        r.method,
        r.faults,
        r.sampler,
        r.reconstruction(),
        r.lost_work,
    )
}

/// Two-sided 95 % quantile of Student's t with `df` degrees of freedom.
pub fn t95(df: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::INFINITY,
        d if d <= 30 => T[d - 1],
        _ => 1.96,
    }
}

/// Mean and 95 % confidence interval of the mean (Student's t over the values); with `log`, of the
/// log values, returned as the geometric mean and its interval (for ratios, which multiply). `None`
/// interval with fewer than two values.
pub fn interval(values: &[f64], log: bool) -> (f64, Option<[f64; 2]>) {
    let v: Vec<f64> = if log {
        values.iter().map(|x| x.max(1e-300).ln()).collect()
    } else {
        values.to_vec()
    };
    let n = v.len();
    let mean = v.iter().sum::<f64>() / n.max(1) as f64;
    let ci = (n >= 2).then(|| {
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
        let h = t95(n - 1) * (var / n as f64).sqrt();
        [mean - h, mean + h]
    });
    if log {
        (mean.exp(), ci.map(|[a, b]| [a.exp(), b.exp()]))
    } else {
        (mean, ci)
    }
}

/// Table 2: one row per configuration, in the order the runs were made, its seeds pooled.
pub fn table2(runs: &[RunResult], reference_spp: u32) -> Vec<Table2Row> {
    let mut groups: Vec<Vec<(&RunResult, RunRow)>> = Vec::new();
    for r in runs {
        let row = run_row(runs, r);
        match groups.iter_mut().find(|g| config(g[0].0) == config(r)) {
            Some(g) => g.push((r, row)),
            None => groups.push(vec![(r, row)]),
        }
    }
    groups
        .into_iter()
        .map(|g| {
            let r0 = g[0].0;
            let n = g.len() as f64;
            let mean = |f: &dyn Fn(&(&RunResult, RunRow)) -> f64| g.iter().map(f).sum::<f64>() / n;
            let avg_rmse: Vec<f64> = g.iter().map(|x| x.0.avg_rmse).collect();
            let (avg_rmse_mean, avg_rmse_ci95) = interval(&avg_rmse, false);
            let loss_factors: Vec<Option<f64>> = g.iter().map(|x| x.1.loss_factor).collect();
            let (loss_factor, loss_factor_ci95) =
                match loss_factors.iter().copied().collect::<Option<Vec<f64>>>() {
                    Some(l) => {
                        let (m, ci) = interval(&l, false);
                        (Some(m), ci)
                    }
                    None => (None, None),
                };
            Table2Row {
                method: r0.method,
                faults: r0.faults,
                sampler: r0.sampler,
                reconstruction: r0.reconstruction(),
                lost_work: r0.lost_work,
                seeds: g.iter().map(|x| x.0.seed).collect(),
                avg_rmse,
                avg_rmse_mean,
                avg_rmse_ci95,
                mean_spp: mean(&|x| x.0.mean_spp),
                reference_spp,
                worst_frame_rmse: mean(&|x| x.1.worst_frame_rmse),
                rel_mse: mean(&|x| x.0.rel_mse),
                min_spp: g.iter().map(|x| x.0.min_spp).min().unwrap_or(0),
                max_spp: g.iter().map(|x| x.0.max_spp).max().unwrap_or(0),
                reference_share: mean(&|x| x.0.reference_share),
                loss_factors,
                loss_factor,
                loss_factor_ci95,
                jobs: mean(&|x| x.1.jobs as f64),
                rejected_fraction: mean(&|x| x.1.rejected_fraction),
                flagged: g
                    .iter()
                    .filter_map(|x| {
                        x.1.flagged
                            .as_ref()
                            .map(|w| format!("seed {}: {w}", x.0.seed))
                    })
                    .collect(),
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
                method: r.method,
                faults: r.faults,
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

fn find(runs: &[RunResult], m: Method, f: FaultModel) -> Option<&RunResult> {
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

/// What a finding claims of its statistic.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Rule {
    AtMost(f64),
    AtLeast(f64),
    Within(f64, f64),
}

impl Rule {
    /// `holds` where the whole interval satisfies the rule, `does not hold` where none of it does,
    /// `not resolved` where it straddles the threshold — or where there is no interval (one seed).
    pub fn verdict(&self, ci: Option<[f64; 2]>) -> &'static str {
        let Some([lo, hi]) = ci else {
            return "not resolved";
        };
        let (yes, no) = match *self {
            Rule::AtMost(t) => (hi <= t, lo > t),
            Rule::AtLeast(t) => (lo >= t, hi < t),
            Rule::Within(a, b) => (a <= lo && hi <= b, hi < a || lo > b),
        };
        if yes {
            "holds"
        } else if no {
            "does not hold"
        } else {
            "not resolved"
        }
    }

    fn threshold(&self) -> serde_json::Value {
        match *self {
            Rule::AtMost(t) | Rule::AtLeast(t) => serde_json::json!(t),
            Rule::Within(a, b) => serde_json::json!([a, b]),
        }
    }

    fn label(&self) -> &'static str {
        match self {
            Rule::AtMost(_) => "at most",
            Rule::AtLeast(_) => "at least",
            Rule::Within(..) => "within",
        }
    }
}

/// A claim measured on one seed's runs: its statistic (a ratio unless `log` is false), the rule it
/// is judged by, and the numbers behind it.
#[derive(Clone, Debug)]
pub struct Claim {
    pub finding: String,
    pub value: f64,
    /// A ratio: pooled over seeds as a geometric mean, its interval on the log scale.
    pub log: bool,
    pub rule: Rule,
    pub numbers: String,
}

/// A claim over every seed (`findings.json`'s objects).
#[derive(Clone, Debug, Serialize)]
pub struct Finding {
    pub finding: String,
    /// The statistic pooled over seeds (for ratios: paired per seed, geometric mean).
    pub ratio: f64,
    pub ci95: Option<[f64; 2]>,
    pub threshold: serde_json::Value,
    /// How `ratio` is held against `threshold`: `at most`, `at least` or `within`.
    pub rule: &'static str,
    pub verdict: &'static str,
    pub seeds: Vec<u32>,
    /// Per seed, in the order of `seeds`.
    pub values: Vec<f64>,
    /// The first seed's numbers.
    pub numbers: String,
}

/// Pools each claim over the seeds that measured it (claims of the same text, in first-seen order).
pub fn pool(per_seed: &[(u32, Vec<Claim>)]) -> Vec<Finding> {
    let mut out: Vec<(Claim, Vec<u32>, Vec<f64>)> = Vec::new();
    for (seed, claims) in per_seed {
        for c in claims {
            match out.iter_mut().find(|o| o.0.finding == c.finding) {
                Some(o) => {
                    o.1.push(*seed);
                    o.2.push(c.value);
                }
                None => out.push((c.clone(), vec![*seed], vec![c.value])),
            }
        }
    }
    out.into_iter()
        .map(|(c, seeds, values)| {
            let (ratio, ci95) = interval(&values, c.log);
            Finding {
                verdict: c.rule.verdict(ci95),
                threshold: c.rule.threshold(),
                rule: c.rule.label(),
                finding: c.finding,
                ratio,
                ci95,
                seeds,
                values,
                numbers: c.numbers,
            }
        })
        .collect()
}

/// The paper's claims on one seed's runs of one sampler, lost-work policy and reconstruction, each
/// with its statistic. `cost_ratio`: the costliest frame's work over the cheapest's, from the
/// reference.
pub fn findings(runs: &[RunResult], cost_ratio: f64) -> Vec<Claim> {
    let mut v = Vec::new();
    let pair = |a: (Method, FaultModel), b: (Method, FaultModel)| {
        Some((find(runs, a.0, a.1)?, find(runs, b.0, b.1)?))
    };
    let ratio = |finding: String, value: f64, rule: Rule, numbers: String| Claim {
        finding,
        value,
        log: true,
        rule,
        numbers,
    };
    for f in paper_faults::ALL {
        let Some((a, m)) = pair((Method::Amqs, f), (Method::Mqs, f)) else {
            continue;
        };
        let q = a.avg_rmse / m.avg_rmse.max(1e-30);
        v.push(ratio(
            format!(
                "AMQS-{} at least {:.0} % below MQS-{} (avg RMSE)",
                f.label().to_uppercase(),
                100.0 * (1.0 - AMQS_GOAL),
                f.label().to_uppercase()
            ),
            q,
            Rule::AtMost(AMQS_GOAL),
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
    if let Some((m, e)) = pair((Method::Mqs, NF), (Method::Etpf, NF)) {
        let q = m.avg_rmse / e.avg_rmse;
        if cost_ratio < 1.5 {
            v.push(ratio(
                "MQS-NF ≈ ETPF-NF where the per-frame cost is constant (within 10 %)".into(),
                q,
                Rule::Within(0.9, 1.1),
                format!("MQS-NF / ETPF-NF = {q:.3}; frame costs vary {cost_ratio:.2}×"),
            ));
        } else {
            v.push(ratio(
                "MQS-NF at least 5 % below ETPF-NF where the per-frame cost varies".into(),
                q,
                Rule::AtMost(0.95),
                format!(
                    "frame costs vary {cost_ratio:.2}×: MQS-NF / ETPF-NF = {q:.3} on the average, worst frame {:.5} against {:.5}; ETPF's frames got {:.0}–{:.0} spp, MQS's {:.0}",
                    worst_frame(m),
                    worst_frame(e),
                    e.frame_mean_spp.iter().copied().fold(f64::MAX, f64::min),
                    e.frame_mean_spp.iter().copied().fold(0.0, f64::max),
                    m.mean_spp
                ),
            ));
        }
    }
    for f in [RF25, RF50] {
        if let Some((m, e)) = pair((Method::Mqs, f), (Method::Etpf, f)) {
            let q = m.avg_rmse / e.avg_rmse;
            let name = f.label().to_uppercase();
            v.push(ratio(
                format!("MQS-{name} no worse than ETPF-{name}"),
                q,
                Rule::AtMost(1.0),
                format!("MQS-{name} / ETPF-{name} = {q:.3}"),
            ));
        }
    }
    if let Some((m, e)) = pair((Method::Mqs, TF50), (Method::Etpf, TF50)) {
        let q = m.avg_rmse / e.avg_rmse;
        v.push(ratio(
            "MQS-TF50 at least 10 % below ETPF-TF50".into(),
            q,
            Rule::AtMost(0.9),
            format!("MQS-TF50 / ETPF-TF50 = {q:.3}"),
        ));
    }
    if let Some((t, r)) = pair((Method::Mqs, TF50), (Method::Mqs, RF50)) {
        let q = t.avg_rmse / r.avg_rmse;
        v.push(ratio(
            "MQS-TF50 ≈ MQS-RF50 (within 10 %)".into(),
            q,
            Rule::Within(0.9, 1.1),
            format!("MQS-TF50 / MQS-RF50 = {q:.3}"),
        ));
    }
    for m in [Method::Mqs, Method::Etpf] {
        let seq: Vec<&RunResult> = [NF, RF25, RF50]
            .into_iter()
            .filter_map(|f| find(runs, m, f))
            .collect();
        if seq.len() == 3 {
            let q = (seq[1].avg_rmse / seq[0].avg_rmse).min(seq[2].avg_rmse / seq[1].avg_rmse);
            v.push(ratio(
                format!(
                    "{} RMSE rises with the fault rate (the smaller of RF25/NF and RF50/RF25 above 1)",
                    m.label().to_uppercase()
                ),
                q,
                Rule::AtLeast(1.0),
                format!(
                    "NF {:.5} → RF25 {:.5} → RF50 {:.5}",
                    seq[0].avg_rmse, seq[1].avg_rmse, seq[2].avg_rmse
                ),
            ));
        }
    }
    // Whether each fault costs only its samples: `loss_findings`, from the table's loss factors.
    if let Some(m) = find(runs, Method::Mqs, NF) {
        let cv = pixel_cv(m);
        v.push(Claim {
            finding: "MQS's spp plane is flat under NF (coefficient of variation of the pixels' spp at most 0.1)".into(),
            value: cv,
            log: false,
            rule: Rule::AtMost(0.1),
            numbers: format!(
                "pixel spp {}..{} (mean {:.1}), coefficient of variation {cv:.3}",
                m.min_spp, m.max_spp, m.mean_spp
            ),
        });
    }
    if let (Some(m), Some(n)) = (find(runs, Method::Mqs, RF50), find(runs, Method::Mqs, NF)) {
        // The paper saw a Gaussian-like spread under RF: its rejected samples were gone for good.
        // Re-issued ahead of new work, they keep every pixel within the work in flight of the others.
        let cv = pixel_cv(m);
        let nf_cv = pixel_cv(n);
        let q = cv / (1.5 * nf_cv + 0.02);
        let numbers = format!(
            "RF50: pixel spp {}..{} around {:.1}, coefficient of variation {cv:.3} (NF {nf_cv:.3}); over 1.5 × NF's + 0.02: {q:.2}",
            m.min_spp, m.max_spp, m.mean_spp
        );
        v.push(if m.lost_work == LostWork::Discard {
            ratio(
                "MQS's spp spreads under RF50 when lost work is discarded (the paper's Gaussian-like spread; coefficient of variation above 1.5 × NF's + 0.02)".into(),
                q,
                Rule::AtLeast(1.0),
                numbers,
            )
        } else {
            ratio(
                "MQS's spp plane stays as flat under RF50 as under NF (coefficient of variation at most 1.5 × NF's + 0.02)".into(),
                q,
                Rule::AtMost(1.0),
                numbers,
            )
        });
    }
    if let Some(e) = find(runs, Method::Etpf, TF50) {
        let q = halves_ratio(e);
        v.push(ratio(
            "ETPF's spp shows two lobes under TF50 (the first half's frames above 1.5 × the second's)".into(),
            q,
            Rule::AtLeast(1.5),
            format!("mean spp of the first half of the frames / the second half = {q:.2}"),
        ));
    }
    v
}

fn ci_text(ci: Option<[f64; 2]>, digits: usize) -> String {
    match ci {
        Some([a, b]) => format!("{a:.digits$}–{b:.digits$}"),
        None => "–".into(),
    }
}

fn md_table2(rows: &[Table2Row]) -> String {
    let mut s = String::from(
        "| method | faults | sampler | reconstruction | lost work | seeds | avg RMSE | 95 % CI | worst frame | min spp | mean spp | max spp | ref. share | loss factor | jobs | rejected |\n|---|---|---|---|---|---:|---:|---|---:|---:|---:|---:|---:|---|---:|---:|\n",
    );
    for r in rows {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {:.5} | {} | {:.5} | {} | {:.1} | {} | {:.1} % | {} | {:.0} | {:.1} %{} |",
            r.method.label().to_uppercase(),
            r.faults.label().to_uppercase(),
            r.sampler.label(),
            r.reconstruction.label(),
            r.lost_work.label(),
            r.seeds.len(),
            r.avg_rmse_mean,
            ci_text(r.avg_rmse_ci95, 5),
            r.worst_frame_rmse,
            r.min_spp,
            r.mean_spp,
            r.max_spp,
            100.0 * r.reference_share,
            match (r.loss_factor, r.loss_factor_ci95) {
                (Some(l), Some(ci)) => format!("{l:.2} ({})", ci_text(Some(ci), 2)),
                (Some(l), None) => format!("{l:.2}"),
                _ => "–".into(),
            },
            r.jobs,
            100.0 * r.rejected_fraction,
            if r.flagged.is_empty() {
                String::new()
            } else {
                format!(" **flagged ({})**", r.flagged.len())
            }
        );
    }
    s
}

/// The reference's spp over the best run's mean spp, at least (else its noise weighs on every ratio).
pub const REFERENCE_TIMES: f64 = 10.0;

/// AMQS's goal: avg RMSE at most this times MQS's at the same deadline and faults.
const AMQS_GOAL: f64 = 0.8;

/// "MQS-RF50": how the report names a method and fault model.
fn run_name(method: Method, faults: FaultModel) -> String {
    format!(
        "{}-{}",
        method.label().to_uppercase(),
        faults.label().to_uppercase()
    )
}

/// One finding per fault model's row: whether it cost only its lost samples, over the seeds whose
/// run is not flagged.
fn loss_findings(rows: &[Table2Row]) -> Vec<Finding> {
    rows.iter()
        .filter(|r| r.faults != NF)
        .map(|r| {
            let kept: Vec<(u32, f64)> = r
                .seeds
                .iter()
                .zip(&r.loss_factors)
                .filter(|(s, _)| !r.flagged.iter().any(|f| f.starts_with(&format!("seed {s}:"))))
                .filter_map(|(s, l)| Some((*s, (*l)?)))
                .collect();
            let per_seed: Vec<(u32, Vec<Claim>)> = kept
                .iter()
                .map(|&(seed, l)| {
                    (
                        seed,
                        vec![Claim {
                            finding: format!(
                                "{} ({}, {}, {}) costs only its lost samples (loss factor at most {LOSS_FACTOR_MAX})",
                                run_name(r.method, r.faults),
                                r.sampler.label(),
                                r.lost_work.label(),
                                r.reconstruction.label()
                            ),
                            value: l,
                            log: false,
                            rule: Rule::AtMost(LOSS_FACTOR_MAX),
                            numbers: format!(
                                "pooled RMSE {l:.2}× that of {}-NF at the same mean spp ({:.1})",
                                r.method.label().to_uppercase(),
                                r.mean_spp
                            ),
                        }],
                    )
                })
                .collect();
            pool(&per_seed).into_iter().next().unwrap_or_else(|| Finding {
                finding: format!(
                    "{} ({}, {}, {}) costs only its lost samples (loss factor at most {LOSS_FACTOR_MAX})",
                    run_name(r.method, r.faults),
                    r.sampler.label(),
                    r.lost_work.label(),
                    r.reconstruction.label()
                ),
                ratio: f64::NAN,
                ci95: None,
                threshold: Rule::AtMost(LOSS_FACTOR_MAX).threshold(),
                rule: "at most",
                verdict: "not resolved",
                seeds: Vec::new(),
                values: Vec::new(),
                numbers: format!(
                    "no {}-NF run whose snapshots reach mean spp {:.1}",
                    r.method.label().to_uppercase(),
                    r.mean_spp
                ),
            })
        })
        .collect()
}

/// Per seed, `a`'s avg RMSE over `b`'s for every configuration where both ran: (label, per-seed
/// claims). `pick(run)` names the run's counterpart's key, or `None` where it has none.
fn paired(
    runs: &[RunResult],
    pick: impl Fn(&RunResult) -> Option<(String, Box<dyn Fn(&RunResult) -> bool + '_>)>,
    rule: Rule,
) -> Vec<Finding> {
    let mut per_seed: Vec<(u32, Vec<Claim>)> = Vec::new();
    for a in runs {
        let Some((finding, is_b)) = pick(a) else {
            continue;
        };
        let Some(b) = runs.iter().find(|b| b.seed == a.seed && is_b(b)) else {
            continue;
        };
        let q = a.avg_rmse / b.avg_rmse.max(1e-30);
        let c = Claim {
            finding,
            value: q,
            log: true,
            rule,
            numbers: format!("avg RMSE {:.5} over {:.5} = {q:.3}", a.avg_rmse, b.avg_rmse),
        };
        match per_seed.iter_mut().find(|(s, _)| *s == a.seed) {
            Some((_, v)) => v.push(c),
            None => per_seed.push((a.seed, vec![c])),
        }
    }
    pool(&per_seed)
}

/// Re-issued lost work against the paper's discarding, run by run (the same method, faults, sampler,
/// reconstruction and seed).
fn lost_work_findings(runs: &[RunResult]) -> Vec<Finding> {
    paired(
        runs,
        |a| {
            (a.lost_work == LostWork::Reissue && a.faults != NF).then(|| {
                let f: Box<dyn Fn(&RunResult) -> bool> = Box::new(move |b: &RunResult| {
                    b.lost_work == LostWork::Discard
                        && (b.method, b.faults, b.sampler, b.reconstruction())
                            == (a.method, a.faults, a.sampler, a.reconstruction())
                });
                (
                    format!(
                        "{} ({}, {}): re-issuing lost work no worse than discarding it (reissue / discard avg RMSE at most 1)",
                        run_name(a.method, a.faults),
                        a.sampler.label(),
                        a.reconstruction().label()
                    ),
                    f,
                )
            })
        },
        Rule::AtMost(1.0),
    )
}

/// Where a method and fault model ran with both samplers: what Owen-Sobol buys over independent
/// samples at the same deadline (no claim of the paper's: a measurement, shown without a verdict).
fn sampler_measurements(runs: &[RunResult]) -> Vec<Finding> {
    paired(
        runs,
        |a| {
            (a.sampler == Sampler::Independent).then(|| {
                let f: Box<dyn Fn(&RunResult) -> bool> = Box::new(move |b: &RunResult| {
                    b.sampler == Sampler::OwenSobol
                        && (b.method, b.faults, b.lost_work, b.reconstruction())
                            == (a.method, a.faults, a.lost_work, a.reconstruction())
                });
                (
                    format!(
                        "What Owen-Sobol buys over independent samples, {} ({}, {}): independent / Owen-Sobol avg RMSE",
                        run_name(a.method, a.faults),
                        a.lost_work.label(),
                        a.reconstruction().label()
                    ),
                    f,
                )
            })
        },
        Rule::AtLeast(1.0),
    )
}

/// Where both reconstructions were measured: what spatio-temporal buys over nearest (a measurement).
fn reconstruction_measurements(runs: &[RunResult]) -> Vec<Finding> {
    paired(
        runs,
        |a| {
            (a.reconstruction() == Some(Reconstruction::Nearest)).then(|| {
                let f: Box<dyn Fn(&RunResult) -> bool> = Box::new(move |b: &RunResult| {
                    b.reconstruction() == Some(Reconstruction::SpatioTemporal)
                        && (b.method, b.faults, b.sampler, b.lost_work)
                            == (a.method, a.faults, a.sampler, a.lost_work)
                });
                (
                    format!(
                        "What spatio-temporal reconstruction buys over nearest, {} ({}, {}): nearest / spatio-temporal avg RMSE",
                        run_name(a.method, a.faults),
                        a.sampler.label(),
                        a.lost_work.label()
                    ),
                    f,
                )
            })
        },
        Rule::AtLeast(1.0),
    )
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
            r.method.label().to_uppercase(),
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

/// Writes the tables (`table2.json/.md/.csv`, `stress.json/.md`), `results.json`, `findings.json`
/// and `report.md` with its figures (the reference's frames, the crops, where AMQS put its samples).
pub fn write_all(
    plan: &Plan,
    reference: &Reference,
    runs: &[RunResult],
    stress: &[RunResult],
    versus: &[super::renderers::Comparison],
) -> Result<(), ExperimentError> {
    let dir = &plan.args.out;
    let rows = table2(runs, reference.spp);
    write(&dir.join("table2.json"), &json(&rows))?;
    write(&dir.join("table2.md"), &md_table2(&rows))?;
    write(&dir.join("table2.csv"), &csv_runs(runs))?;
    write(
        &dir.join("results.json"),
        &json(&serde_json::json!({ "table2": runs, "stress": stress })),
    )?;
    let srows = stress_rows(plan, stress);
    if !stress.is_empty() {
        write(&dir.join("stress.json"), &json(&srows))?;
        write(
            &dir.join("stress.md"),
            &(md_scenarios(plan) + "\n" + &md_stress(&srows)),
        )?;
    }
    let cost = FrameCost::of(reference);
    let judged = judge(plan, runs, &rows, cost.ratio());
    write(&dir.join("findings.json"), &json(&judged.findings))?;
    let figures = draw_figures(dir, plan, reference, runs)?;
    let mut report = md_setup(plan, reference, runs, &rows, &cost);
    report += &format!("## Table 2\n\n{}\n", md_table2(&rows));
    report += &md_findings(&judged);
    report += &md_figures(plan, &figures);
    if !stress.is_empty() {
        report += &format!(
            "## Stability (`--stress`)\n\n{}\n{}\n![](stress_rmse_per_frame.png)\n\n",
            md_scenarios(plan),
            md_stress(&srows)
        );
    }
    report += &md_versus(versus);
    report += &md_runs(dir, plan, runs, stress);
    write(&dir.join("report.md"), &report)
}

/// One line per run: every seed's numbers, for whoever pools them otherwise.
fn csv_runs(runs: &[RunResult]) -> String {
    let mut csv = String::from(
        "method,faults,sampler,reconstruction,lost_work,seed,avg_rmse,worst_frame_rmse,rel_mse,min_spp,mean_spp,max_spp,reference_share,loss_factor,jobs,rejected_fraction,flagged\n",
    );
    for r in runs {
        let row = run_row(runs, r);
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            r.method.label(),
            r.faults.label(),
            r.sampler.label(),
            r.summary.reconstruction,
            r.lost_work.label(),
            r.seed,
            r.avg_rmse,
            row.worst_frame_rmse,
            r.rel_mse,
            r.min_spp,
            r.mean_spp,
            r.max_spp,
            r.reference_share,
            row.loss_factor.map_or(String::new(), |l| l.to_string()),
            row.jobs,
            row.rejected_fraction,
            row.flagged.is_some()
        );
    }
    csv
}

/// The stability scenarios, one line each.
fn md_scenarios(plan: &Plan) -> String {
    let mut md = String::new();
    for sc in plan.stress_scenarios() {
        let _ = writeln!(md, "- **{}**: {}", sc.name, sc.what);
    }
    md
}

/// The spread of the frames' cost (rays per frame over the mean) in the reference.
struct FrameCost {
    min: f64,
    max: f64,
}

impl FrameCost {
    fn of(reference: &Reference) -> FrameCost {
        let (min, max) = reference
            .stats
            .frame_cost()
            .iter()
            .fold((f64::MAX, 0.0f64), |(a, b), &c| (a.min(c), b.max(c)));
        FrameCost { min, max }
    }

    /// The costliest frame's work over the cheapest's.
    fn ratio(&self) -> f64 {
        self.max / self.min.max(1e-12)
    }
}

/// The report's head: how to regenerate it, Table 1 (the paper's setup) and every setting the
/// numbers depend on.
fn md_setup(
    plan: &Plan,
    reference: &Reference,
    runs: &[RunResult],
    rows: &[Table2Row],
    cost: &FrameCost,
) -> String {
    let b = &plan.base.settings;
    let (cmin, cmax, cost_ratio) = (cost.min, cost.max, cost.ratio());
    let deadline = runs.first().map_or(0.0, |r| r.deadline_s);
    let mut r = String::new();
    let _ = writeln!(r, "# gridlight experiment\n");
    let _ = writeln!(r, "Regenerate with:\n\n```\n{}\n```\n", plan.command);
    let _ = writeln!(r, "## Table 1\n");
    let _ = writeln!(
        r,
        "| scene | frames | resolution | reference spp | reference time | deadline | workers | seeds |\n|---|---:|---|---:|---:|---:|---:|---|"
    );
    let _ = writeln!(
        r,
        "| `{}` | {} | {}×{} | {} | {:.1} s | {} = {deadline:.2} s | {} | {} |\n",
        b.scene,
        b.frames.len(),
        b.width,
        b.height,
        reference.spp,
        reference.stats.seconds,
        plan.args.deadline,
        plan.speeds.len(),
        plan.seeds
            .iter()
            .map(|s| s.to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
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
        "- reference: {} spp as two independent halves (seeds {:#x} and {:#x}, independent of the runs'), rendered by the same renderer in {:.1} s on {} ({:.2} M rays/s, {:.0} k samples/s){}",
        reference.spp,
        reference.seeds[0],
        reference.seeds[1],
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
    let best = runs.iter().map(|x| x.mean_spp).fold(0.0, f64::max);
    let times = reference.spp as f64 / best.max(1e-12);
    let _ = writeln!(
        r,
        "- the reference has {times:.2}× the mean spp of the best run ({best:.2}): {} (at least {REFERENCE_TIMES}× wanted, within 1 %: a {}-deadline run reaches at best that share of the reference's spp); its own noise (from its halves' difference) is {:.1}–{:.1} % of the runs' MSE (column ref. share)",
        if times >= 0.99 * REFERENCE_TIMES {
            "enough"
        } else {
            "**too few**: its noise weighs on every ratio"
        },
        format_args!("{:.0} %", 100.0 / REFERENCE_TIMES),
        100.0
            * rows
                .iter()
                .map(|x| x.reference_share)
                .fold(f64::MAX, f64::min),
        100.0 * rows.iter().map(|x| x.reference_share).fold(0.0, f64::max)
    );
    let _ = writeln!(
        r,
        "- per-frame cost (rays per frame over the mean, from the reference): {cmin:.2}–{cmax:.2}, max/min = {cost_ratio:.2}"
    );
    let _ = writeln!(
        r,
        "- deadline {} = {deadline:.2} s{}; {} workers{}; clock: {}",
        plan.args.deadline,
        if plan.args.deadline.trim().ends_with('%') {
            format!(
                " (of the reference's time on this grid: {:.1} s over the grid's speed of {:.2} reference workers)",
                reference.stats.seconds,
                plan.grid_speed()
            )
        } else {
            String::new()
        },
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
            .map(|s| match s {
                Sampler::Independent =>
                    "independent (a hash per sample and dimension: the paper's setting)",
                Sampler::OwenSobol => "owen-sobol (Owen-scrambled Sobol per pixel)",
            })
            .collect::<Vec<_>>()
            .join(", ")
    );
    let _ = writeln!(
        r,
        "- lost work: {}",
        plan.lost_works
            .iter()
            .map(|l| match l {
                LostWork::Reissue =>
                    "reissue (a rejected or lost job's pixels and sample indices handed out again before new work)",
                LostWork::Discard =>
                    "discard (the paper's MQS: later passes cover its pixels; their sample indices keep the hole)",
            })
            .collect::<Vec<_>>()
            .join(", ")
    );
    let _ = writeln!(
        r,
        "- reconstruction of pixels without samples: {}",
        plan.reconstructions
            .iter()
            .map(|h| match h {
                Reconstruction::Nearest =>
                    "nearest (the paper's: the nearest sampled pixel of the same frame)",
                Reconstruction::SpatioTemporal =>
                    "spatio-temporal (the same pixel in the previous or next frame where sampled there, else the nearest in the frame)",
            })
            .collect::<Vec<_>>()
            .join(", ")
    );
    let _ = writeln!(
        r,
        "- RMSE: per frame over pixels and R, G, B of the reconstructed output against the reference; avg = mean over frames; 95 % CI: Student's t over the seeds"
    );
    let _ = writeln!(
        r,
        "- loss factor: the run's RMSE over every pixel of every frame, over the one its method's NF run had at the same mean spp (from the NF run's store snapshots, interpolated log–log; ETPF's NF snapshots hold finished and empty frames, so its NF end point is carried along MQS-NF's curve); 1 = the faults cost only their samples. jobs: results returned or lost; rejected: rejected results over returned ones, flagged when outside the 99 % binomial band of the fault model's rate\n"
    );
    r
}

/// A run left out of the findings: its seed, configuration, and why.
struct Flagged {
    seed: u32,
    method: Method,
    faults: FaultModel,
    sampler: Sampler,
    lost_work: LostWork,
    why: String,
}

/// The findings, measured: the runs left out and why, the runs with few jobs, the paper's claims
/// pooled over the seeds (`findings.json`), and the measurements shown without a verdict.
struct Judged {
    flagged: Vec<Flagged>,
    /// "MQS-RF50 seed 3 (120)": runs of fewer than 200 jobs.
    few_jobs: Vec<String>,
    findings: Vec<Finding>,
    measured: Vec<Finding>,
}

fn judge(plan: &Plan, runs: &[RunResult], rows: &[Table2Row], cost_ratio: f64) -> Judged {
    let first_rec = plan.reconstructions[0];
    let flagged = runs
        .iter()
        .filter_map(|x| {
            run_row(runs, x).flagged.map(|why| Flagged {
                seed: x.seed,
                method: x.method,
                faults: x.faults,
                sampler: x.sampler,
                lost_work: x.lost_work,
                why,
            })
        })
        .collect();
    let few_jobs = runs
        .iter()
        .filter(|x| x.reconstruction() == Some(first_rec))
        .filter_map(|x| {
            let jobs = run_row(runs, x).jobs;
            (jobs < 200)
                .then(|| format!("{} seed {} ({jobs})", run_name(x.method, x.faults), x.seed))
        })
        .collect();
    // The paper's claims within each sampler's and lost-work policy's runs (the first
    // reconstruction's), seed by seed; then what each fault cost; then re-issue against discard.
    let kept: Vec<RunResult> = runs
        .iter()
        .filter(|x| run_row(runs, x).flagged.is_none())
        .cloned()
        .collect();
    let mut findings: Vec<Finding> = Vec::new();
    let groups = plan.samplers.len() * plan.lost_works.len();
    for &sampler in &plan.samplers {
        for &lost in &plan.lost_works {
            let per_seed: Vec<(u32, Vec<Claim>)> = plan
                .seeds
                .iter()
                .map(|&seed| {
                    let of: Vec<RunResult> = kept
                        .iter()
                        .filter(|x| {
                            x.sampler == sampler
                                && x.lost_work == lost
                                && x.seed == seed
                                && x.reconstruction() == Some(first_rec)
                        })
                        .cloned()
                        .collect();
                    (seed, self::findings(&of, cost_ratio))
                })
                .collect();
            for mut f in pool(&per_seed) {
                if groups > 1 {
                    f.finding = format!("[{}, {}] {}", sampler.label(), lost.label(), f.finding);
                }
                findings.push(f);
            }
        }
    }
    // What each fault cost and what re-issue buys, on the first reconstruction's runs (the others
    // differ only where pixels have no sample: the reconstruction measurements below).
    let first_rows: Vec<Table2Row> = rows
        .iter()
        .filter(|x| x.reconstruction == Some(first_rec))
        .cloned()
        .collect();
    let first_kept: Vec<RunResult> = kept
        .iter()
        .filter(|x| x.reconstruction() == Some(first_rec))
        .cloned()
        .collect();
    findings.extend(loss_findings(&first_rows));
    findings.extend(lost_work_findings(&first_kept));
    // The reconstructions differ only where a pixel has no sample: compared where some seed's run
    // left one.
    let holes = |x: &RunResult| {
        kept.iter().any(|y| {
            (y.method, y.faults, y.sampler, y.lost_work)
                == (x.method, x.faults, x.sampler, x.lost_work)
                && y.min_spp == 0
        })
    };
    let with_holes: Vec<RunResult> = kept.iter().filter(|x| holes(x)).cloned().collect();
    let mut measured = sampler_measurements(&first_kept);
    measured.extend(reconstruction_measurements(&with_holes));
    Judged {
        flagged,
        few_jobs,
        findings,
        measured,
    }
}

fn md_findings(judged: &Judged) -> String {
    let mut r = String::new();
    let _ = writeln!(
        r,
        "## Findings\n\nEach finding's statistic is measured on every seed (ratios paired: both runs of a ratio share a seed) and pooled: ratios as a geometric mean with its 95 % interval on the log scale. A finding **holds** when its whole interval satisfies it, **does not hold** when none of it does, and is **not resolved** when the interval straddles the threshold (or with one seed, which has no interval). `findings.json` holds them with every seed's value.\n"
    );
    for x in &judged.flagged {
        let _ = writeln!(
            r,
            "- {} ({}, {}), seed {}, is left out of the findings: {}",
            run_name(x.method, x.faults),
            x.sampler.label(),
            x.lost_work.label(),
            x.seed,
            x.why
        );
    }
    if !judged.few_jobs.is_empty() {
        let _ = writeln!(
            r,
            "- fewer than 200 jobs (the volume or the deadline allowed no more): {}",
            judged.few_jobs.join(", ")
        );
    }
    for f in &judged.findings {
        let mark = match f.verdict {
            "holds" => "holds".to_string(),
            v => format!("**{v}**"),
        };
        let _ = writeln!(
            r,
            "- {}: {mark} — {:.3} (95 % CI {}) over {} seed{}; seed {}: {}",
            f.finding,
            f.ratio,
            ci_text(f.ci95, 3),
            f.seeds.len(),
            if f.seeds.len() == 1 { "" } else { "s" },
            f.seeds.first().copied().unwrap_or(0),
            f.numbers
        );
    }
    for m in &judged.measured {
        let _ = writeln!(
            r,
            "- {}: ×{:.2} (95 % CI {}) over {} seed{}",
            m.finding,
            m.ratio,
            ci_text(m.ci95, 2),
            m.seeds.len(),
            if m.seeds.len() == 1 { "" } else { "s" },
        );
    }
    r
}

/// The figures the report draws itself, and what they show.
struct Figures {
    /// The reference's frames in `frames.png`.
    shown: Vec<u32>,
    /// The rows of `crops.png`.
    crop_rows: Vec<String>,
    /// `amqs_spp.png`: the run shown, its frame, and the spp from dark to bright.
    adaptive: Option<(String, u32, (u32, u32))>,
}

/// Draws `frames.png` and `crops.png` (Fig 3 and 5), and `amqs_spp.png`: where the adaptive schedule
/// put its samples in its first run (NF where it ran), middle frame.
fn draw_figures(
    dir: &Path,
    plan: &Plan,
    reference: &Reference,
    runs: &[RunResult],
) -> Result<Figures, ExperimentError> {
    let b = &plan.base.settings;
    let (shown, crop_rows) = super::plots::frames_and_crops(dir, plan, reference, runs)?;
    let adaptive = runs
        .iter()
        .filter(|x| x.method == Method::Amqs)
        .min_by_key(|x| (x.faults != NF, x.sampler != Sampler::OwenSobol));
    let adaptive = match adaptive {
        Some(a) => {
            let f = b.frames.start + b.frames.len() as u32 / 2;
            let out = super::metrics::read_outputs(&a.dir, f..f + 1)?;
            let range = super::plots::spp_map(
                &dir.join("amqs_spp.png"),
                (b.width, b.height),
                &reference.frames[(f - b.frames.start) as usize],
                &out.spp[0],
            )?;
            Some((run_name(a.method, a.faults), f, range))
        }
        None => None,
    };
    Ok(Figures {
        shown,
        crop_rows,
        adaptive,
    })
}

fn md_figures(plan: &Plan, figures: &Figures) -> String {
    let b = &plan.base.settings;
    let mut r = String::new();
    let _ = writeln!(
        r,
        "\n## Figures\n\n- The reference's frames {} (Fig 3): ![](frames.png)\n- The central crop of frame {} for each method (rows: {}) × fault model (columns: {}), seed {}, {}, lost work {} (Fig 5): ![](crops.png)\n- RMSE per frame, each configuration's mean over its seeds with the band from the lowest to the highest (Fig 4): ![](rmse_per_frame.png)\n- Pixels per frame and spp, pooled over the seeds (Fig 6): ![](count_vs_spp.png)\n- RMSE against time (first seed), log–log, with the ideal 1/√t: ![](speed_accuracy.png)",
        figures
            .shown
            .iter()
            .map(|f| f.to_string())
            .collect::<Vec<_>>()
            .join(", "),
        figures.shown.get(1).copied().unwrap_or(b.frames.start),
        figures.crop_rows.join(", "),
        plan.faults
            .iter()
            .map(|f| f.label().to_uppercase())
            .collect::<Vec<_>>()
            .join(", "),
        plan.seeds[0],
        plan.samplers[0].label(),
        plan.lost_works[0].label()
    );
    if let Some((name, f, (lo, hi))) = &figures.adaptive {
        let _ = writeln!(
            r,
            "- Where {name} put its samples, frame {f}: the reference, and the spp of each pixel from {lo} (dark) to {hi} (bright): ![](amqs_spp.png)",
        );
    }
    let _ = writeln!(r);
    r
}

fn md_versus(versus: &[super::renderers::Comparison]) -> String {
    let mut r = String::new();
    if versus.is_empty() {
        return r;
    }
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
    r
}

/// Every run's folder and sample accounting (the first reconstruction's rows: the others are the
/// same runs).
fn md_runs(dir: &Path, plan: &Plan, runs: &[RunResult], stress: &[RunResult]) -> String {
    let mut r = String::new();
    let _ = writeln!(r, "## Runs\n");
    let first = Some(plan.reconstructions[0]);
    let (replayed, rendered) = runs
        .iter()
        .chain(stress)
        .filter(|x| x.reconstruction() == first)
        .fold((0u64, 0u64), |(a, b), x| {
            (a + x.replayed_samples, b + x.rendered_samples)
        });
    if replayed + rendered > 0 {
        let _ = writeln!(
            r,
            "The runs took {replayed} samples from the sample tapes and rendered {rendered} ({:.1} % replayed).\n",
            100.0 * replayed as f64 / (replayed + rendered) as f64
        );
    }
    for x in runs
        .iter()
        .chain(stress)
        .filter(|x| x.reconstruction() == first)
    {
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
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model(label: &str) -> FaultModel {
        FaultModel::parse(label).unwrap()
    }

    #[test]
    fn realised_rates_outside_the_99_percent_band_are_flagged() {
        // RF50 over 400 results: the band is 50 % ± 6.4 %.
        assert_eq!(binomial_flag(model("rf50"), 200, 400, (0.0, 0.0)), None);
        assert_eq!(binomial_flag(model("rf50"), 225, 400, (0.0, 0.0)), None);
        assert!(binomial_flag(model("rf50"), 230, 400, (0.0, 0.0)).is_some());
        assert!(binomial_flag(model("rf50"), 170, 400, (0.0, 0.0)).is_some());
        // TF50's mean rate is 50 %.
        assert_eq!(binomial_flag(model("tf50"), 205, 400, (0.0, 0.0)), None);
        // The report's example: 67 % of a handful of jobs is inside the band of so few...
        assert_eq!(binomial_flag(model("rf50"), 4, 6, (0.0, 0.0)), None);
        // ...and far outside it over 240.
        assert!(
            binomial_flag(model("rf50"), 161, 240, (0.0, 0.0))
                .unwrap()
                .contains("outside the 99 % band")
        );
        assert_eq!(binomial_flag(model("nf"), 0, 300, (0.0, 0.0)), None);
        // TF50 whose results came back mostly in its second half (rate 75 %): 60 % rejected is what
        // the model predicts there, though outside the band of its 50 % mean rate.
        let (early, late) = (100.0, 300.0);
        let expected = (0.25 * early + 0.75 * late, 0.25 * 0.75 * (early + late));
        assert!(binomial_flag(model("tf50"), 240, 400, (0.0, 0.0)).is_some());
        assert_eq!(binomial_flag(model("tf50"), 250, 400, expected), None);
        assert!(binomial_flag(model("tf50"), 200, 400, expected).is_some());
        assert!(binomial_flag(model("nf"), 1, 300, (0.0, 0.0)).is_some());
    }

    /// A run at uniform spp whose snapshots fall as 1/√spp.
    fn run(method: &str, faults: &str, mean_spp: f64, rmse_all: f64, curve: bool) -> RunResult {
        RunResult {
            method: Method::parse(method).unwrap(),
            faults: model(faults),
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
        let rows = table2(&runs, 64);
        let l: Vec<f64> = rows.iter().map(|r| r.loss_factor.unwrap()).collect();
        assert!((l[0] - 1.0).abs() < 1e-12, "{l:?}");
        assert!((l[1] - 1.0).abs() < 1e-9, "{l:?}");
        assert!((l[2] - 2.0).abs() < 1e-9, "{l:?}");
        assert!((l[3] - 1.0).abs() < 1e-12, "{l:?}");
        // ETPF along MQS-NF's curve through ETPF-NF's end point.
        assert!((l[4] - 1.0).abs() < 1e-9, "{l:?}");
        // One seed: a finding has no interval and so no verdict, whatever its value.
        let found = loss_findings(&rows);
        assert_eq!(found.len(), 3);
        assert!((found[0].ratio - 1.0).abs() < 1e-9);
        assert!(found.iter().all(|f| f.verdict == "not resolved"));
        // Without an NF run there is nothing to compare with.
        assert_eq!(table2(&runs[1..2], 64)[0].loss_factor, None);
    }

    #[test]
    fn snapshots_are_placed_at_the_spp_they_held() {
        // The store lags the grid by one sample per pixel at every snapshot before the last.
        let held = |t: f64| if t < 8.0 { 2.0 * t - 1.0 } else { 16.0 };
        let c = 0.04;
        let nf = RunResult {
            method: Method::Mqs,
            faults: NF,
            mean_spp: 16.0,
            rmse_all: c / 4.0,
            curve: (1..=8)
                .map(|i| (i as f64, c / held(i as f64).sqrt()))
                .collect(),
            curve_spp: (1..=8).map(|i| held(i as f64)).collect(),
            ..RunResult::default()
        };
        let rf = RunResult {
            method: Method::Mqs,
            faults: RF50,
            mean_spp: 7.0,
            rmse_all: c / 7f64.sqrt(),
            ..RunResult::default()
        };
        let l = table2(&[nf.clone(), rf.clone()], 64)[1]
            .loss_factor
            .unwrap();
        assert!((l - 1.0).abs() < 1e-9, "{l}");
        // Placed at spp ∝ t instead, the lagging snapshots would make the fault look cheaper.
        let old = RunResult {
            curve_spp: Vec::new(),
            ..nf
        };
        let l = table2(&[old, rf], 64)[1].loss_factor.unwrap();
        assert!(l < 0.97, "{l}");
    }

    /// Known intervals: n = 5 values 1..5 have mean 3, s = √2.5, t₄ = 2.776: 3 ± 2.776·√(2.5/5).
    #[test]
    fn intervals_are_students_t_over_the_seeds() {
        let (m, ci) = interval(&[1.0, 2.0, 3.0, 4.0, 5.0], false);
        let h = 2.776 * (2.5f64 / 5.0).sqrt();
        assert!((m - 3.0).abs() < 1e-12);
        let [lo, hi] = ci.unwrap();
        assert!((lo - (3.0 - h)).abs() < 1e-9 && (hi - (3.0 + h)).abs() < 1e-9);
        // Ratios pool on the log scale: 0.5 and 2 average to 1.
        let (g, _) = interval(&[0.5, 2.0], true);
        assert!((g - 1.0).abs() < 1e-12);
        assert_eq!(interval(&[0.7], true).1, None);
    }

    #[test]
    fn verdicts_follow_the_whole_interval() {
        let at_most = Rule::AtMost(0.9);
        assert_eq!(at_most.verdict(Some([0.80, 0.88])), "holds");
        assert_eq!(at_most.verdict(Some([0.85, 0.95])), "not resolved");
        assert_eq!(at_most.verdict(Some([0.91, 0.99])), "does not hold");
        assert_eq!(at_most.verdict(None), "not resolved");
        let within = Rule::Within(0.9, 1.1);
        assert_eq!(within.verdict(Some([0.95, 1.05])), "holds");
        assert_eq!(within.verdict(Some([1.05, 1.2])), "not resolved");
        assert_eq!(within.verdict(Some([1.15, 1.2])), "does not hold");
        assert_eq!(Rule::AtLeast(1.5).verdict(Some([1.6, 2.0])), "holds");
        assert_eq!(
            Rule::AtLeast(1.5).verdict(Some([1.0, 1.4])),
            "does not hold"
        );
    }

    /// Five seeds of MQS and ETPF under TF50, MQS 0.8× ETPF on each give or take noise: the paired
    /// ratio holds "at least 10 % below"; with one seed it is not resolved; where MQS is 0.9× ± 0.05
    /// the interval straddles 0.9.
    #[test]
    fn findings_pool_paired_ratios_over_seeds() {
        let run = |method: Method, seed: u32, rmse: f64| RunResult {
            method,
            faults: TF50,
            seed,
            avg_rmse: rmse,
            ..RunResult::default()
        };
        let per_seed = |q: &dyn Fn(u32) -> f64| -> Vec<(u32, Vec<Claim>)> {
            (1..=5)
                .map(|s| {
                    let e = 0.01 * (1.0 + 0.1 * s as f64);
                    let runs = vec![run(Method::Mqs, s, q(s) * e), run(Method::Etpf, s, e)];
                    (s, findings(&runs, 1.0))
                })
                .collect()
        };
        let name = "MQS-TF50 at least 10 % below ETPF-TF50";
        let get = |v: Vec<Finding>| v.into_iter().find(|f| f.finding == name).unwrap();
        let f = get(pool(&per_seed(&|s| 0.8 + 0.01 * (s as f64 - 3.0))));
        assert_eq!(f.seeds, vec![1, 2, 3, 4, 5]);
        assert!((f.ratio - 0.8).abs() < 0.005, "{f:?}");
        assert_eq!(f.verdict, "holds", "{f:?}");
        assert_eq!(f.threshold, serde_json::json!(0.9));
        let one = get(pool(&per_seed(&|_| 0.8)[..1]));
        assert_eq!(one.verdict, "not resolved");
        let f = get(pool(&per_seed(&|s| {
            0.9 + 0.05 * if s % 2 == 0 { 1.0 } else { -1.0 }
        })));
        assert_eq!(f.verdict, "not resolved", "{f:?}");
        let f = get(pool(&per_seed(&|s| 1.0 + 0.01 * s as f64)));
        assert_eq!(f.verdict, "does not hold", "{f:?}");
    }
}
