//! `gridlight-master experiment` end to end on lavapipe, at a toy size: the reference is rendered once
//! and then found in the cache; every method × fault combination runs on the simulated grid through
//! the real scheduler, store and renderer; the same command twice gives byte-identical tables; the
//! stress scenarios complete with their samples accounted for; the charts are real images.

use std::path::Path;
use std::process::Command;

use serde_json::Value;

use gridlight_tests::bin;

/// Ten times the runs' spp, as the paper's rule asks: the reference's own noise is then a small share
/// of a run's error (at 64 spp, as noisy as the runs, it was a third and pulled every ratio to 1).
const REFERENCE_SPP: f64 = 640.0;
/// Of the reference's time on the grid: the runs reach about this share of its spp, whatever the
/// grid's size (the paper's rule).
const DEADLINE: f64 = 0.1;

/// Runs the experiment at the toy size; `set` replaces a default flag's value or adds a flag
/// (`("--stress", "")` for a switch, `("--seed", "-")` to leave a default flag out).
fn experiment(out: &Path, cache: &Path, set: &[(&str, &str)]) -> String {
    let mut flags: Vec<(&str, &str)> = vec![
        ("--frames", "0..6"),
        ("--width", "32"),
        ("--height", "24"),
        ("--reference-spp", "640"),
        ("--workers", "2"),
        ("--methods", "mqs,amqs,etpf"),
        ("--faults", "nf,rf50,tf50"),
        ("--deadline", "10%"),
        ("--seed", "3"),
    ];
    for &(k, v) in set {
        if v == "-" {
            flags.retain(|f| f.0 != k);
            continue;
        }
        match flags.iter_mut().find(|f| f.0 == k) {
            Some(f) => f.1 = v,
            None => flags.push((k, v)),
        }
    }
    let mut cmd = Command::new(bin("gridlight-master"));
    cmd.arg("experiment");
    for (k, v) in flags {
        cmd.arg(k);
        if !v.is_empty() {
            cmd.arg(v);
        }
    }
    let o = cmd
        .arg("--reference-cache")
        .arg(cache)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(o.status.success(), "experiment failed:\n{stderr}");
    stderr
}

/// The 95 % interval of the mean of three values (Student's t, 2 degrees of freedom: 4.303).
fn t_interval(v: &[f64]) -> (f64, f64) {
    assert_eq!(v.len(), 3);
    let m = v.iter().sum::<f64>() / 3.0;
    let s = (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / 2.0).sqrt();
    let h = 4.303 * s / 3f64.sqrt();
    (m - h, m + h)
}

fn json(p: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())))
        .unwrap()
}

fn row<'a>(rows: &'a [Value], method: &str, faults: &str) -> &'a Value {
    rows.iter()
        .find(|r| r["method"] == method && r["faults"] == faults)
        .unwrap_or_else(|| panic!("no row {method}-{faults}"))
}

/// A chart: the PNG decodes to a picture with many colours (lines, text, axes), the SVG names what
/// it shows.
fn check_chart(dir: &Path, stem: &str, svg_must_name: &str) {
    let png = image::open(dir.join(format!("{stem}.png")))
        .unwrap_or_else(|e| panic!("{stem}.png: {e}"))
        .to_rgb8();
    let colours: std::collections::HashSet<[u8; 3]> = png.pixels().map(|p| p.0).collect();
    assert!(
        colours.len() > 20,
        "{stem}.png has only {} colours",
        colours.len()
    );
    let svg = std::fs::read_to_string(dir.join(format!("{stem}.svg"))).unwrap();
    assert!(svg.starts_with("<svg"), "{stem}.svg is not an SVG");
    assert!(
        svg.contains(svg_must_name),
        "{stem}.svg does not name {svg_must_name}"
    );
}

/// The accounting of one run of an experiment, recounted from its own output files (every frame's spp
/// channel against the summary's samples_accepted, no pixel above the passes handed out), not taken
/// from the flags the experiment computed for itself — which must then agree.
fn recount(run: &Value) {
    let dir = Path::new(run["dir"].as_str().expect("a run's dir"));
    gridlight_tests::check_counts(dir);
    assert_eq!(run["samples_conserved"], true, "{}", dir.display());
    assert_eq!(run["within_passes"], true, "{}", dir.display());
}

#[test]
fn the_virtual_grid_reproduces_its_tables_and_accounts_for_every_sample() {
    let _one = gridlight_tests::one_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let a = tmp.path().join("a");
    let b = tmp.path().join("b");
    let first = experiment(&a, &cache, &[]);
    assert!(first.contains("rendering half of the reference"), "{first}");
    let second = experiment(&b, &cache, &[]);
    assert!(
        second.contains("cached") && !second.contains("rendering half of the reference"),
        "the second run must take the reference from the cache:\n{second}"
    );

    // Same seed, same reference → the same tables, byte for byte.
    let ta = std::fs::read(a.join("table2.json")).unwrap();
    assert_eq!(ta, std::fs::read(b.join("table2.json")).unwrap());
    assert_eq!(
        std::fs::read(a.join("table2.csv")).unwrap(),
        std::fs::read(b.join("table2.csv")).unwrap()
    );

    let rows: Vec<Value> = serde_json::from_slice(&ta).unwrap();
    assert_eq!(rows.len(), 9);
    for r in &rows {
        let mut keys: Vec<&str> = r.as_object().unwrap().keys().map(|k| k.as_str()).collect();
        keys.sort_unstable();
        assert_eq!(
            keys,
            [
                "avg_rmse",
                "avg_rmse_ci95",
                "avg_rmse_mean",
                "faults",
                "flagged",
                "jobs",
                "loss_factor",
                "loss_factor_ci95",
                "loss_factors",
                "lost_work",
                "max_spp",
                "mean_spp",
                "method",
                "min_spp",
                "reconstruction",
                "reference_share",
                "reference_spp",
                "rejected_fraction",
                "rel_mse",
                "sampler",
                "seeds",
                "worst_frame_rmse"
            ]
        );
        assert_eq!(r["sampler"], "owen-sobol");
        assert_eq!(r["reconstruction"], "spatio-temporal");
        assert_eq!(r["lost_work"], "reissue");
        assert_eq!(r["seeds"], serde_json::json!([3]));
        assert_eq!(r["reference_spp"], 640);
        // One seed: its value, and no interval.
        assert_eq!(r["avg_rmse"][0], r["avg_rmse_mean"]);
        assert!(r["avg_rmse_ci95"].is_null(), "{r}");
        // Enough results for a fault model's rate to mean something, and realised near it.
        assert!(r["jobs"].as_f64().unwrap() >= 200.0, "{r}");
        assert_eq!(r["flagged"], serde_json::json!([]), "{r}");
        // The reference's noise is a share of the runs' error: at ten times their spp, about a tenth
        // for MQS-NF (more under faults' fewer samples would be less; AMQS's lower error, more).
        let share = r["reference_share"].as_f64().unwrap();
        assert!(share > 0.0 && share < 0.3, "{r}");
    }
    // The paper's deadline rule: P % of the reference's time on the grid (its time over the grid's
    // speed, 2 workers), so the runs reach P % of its spp — not P % per worker.
    let budget = DEADLINE * REFERENCE_SPP;
    let mqs_nf = row(&rows, "mqs", "nf");
    let mean = mqs_nf["mean_spp"].as_f64().unwrap();
    assert!(
        (mean - budget).abs() <= 0.1 * budget,
        "MQS-NF mean spp {mean}, budget {budget}"
    );
    // MQS without faults: every pixel within one pass of every other.
    let (lo, hi) = (
        mqs_nf["min_spp"].as_u64().unwrap(),
        mqs_nf["max_spp"].as_u64().unwrap(),
    );
    assert!(hi - lo <= 1, "MQS-NF spp {lo}..{hi}");
    // Half the results rejected: about half the samples, and a larger error.
    let mqs_rf50 = row(&rows, "mqs", "rf50");
    let ratio = mqs_rf50["mean_spp"].as_f64().unwrap() / mean;
    assert!(
        (0.3..=0.7).contains(&ratio),
        "RF50 keeps {ratio} of NF's samples"
    );
    assert!(
        mqs_rf50["avg_rmse_mean"].as_f64().unwrap() > mqs_nf["avg_rmse_mean"].as_f64().unwrap()
    );
    // Lost work re-issued keeps each pixel's indices a prefix: the faults cost about their samples
    // (holes in the sequences cost ×2.6–3.4 here before).
    for f in ["rf50", "tf50"] {
        let l = row(&rows, "mqs", f)["loss_factor"].as_f64().unwrap();
        assert!(l <= 1.3, "MQS-{f} loss factor {l}");
        let q = row(&rows, "mqs", f)["rejected_fraction"].as_f64().unwrap();
        assert!((0.35..=0.65).contains(&q), "MQS-{f} rejected {q}");
    }
    // AMQS: the same walks, samples where the error is — every pixel has the floor of 4 visits, some
    // far more — and a lower avg RMSE than MQS's under the same faults, by the table. Measured here
    // against the 640-spp reference (2026-12-22): AMQS / MQS = 0.696 (NF), 0.505 (RF50), 0.454
    // (TF50); worst frames 0.629, 0.490, 0.456. Against the 64-spp reference of before, as noisy as a
    // run, the same comparison measured 0.892, 0.672, 0.664: its noise added the same to both RMSEs
    // and pulled every ratio towards 1. Bounds: 0.8 for each (the report's own goal), no worst frame
    // above MQS's. An AMQS that picked like MQS gives about 1.
    let mut amqs_over_mqs = Vec::new();
    for (f, bound) in [("nf", 0.8), ("rf50", 0.8), ("tf50", 0.8)] {
        let a = row(&rows, "amqs", f);
        let m = row(&rows, "mqs", f);
        let (lo, hi) = (
            a["min_spp"].as_u64().unwrap(),
            a["max_spp"].as_u64().unwrap(),
        );
        assert!(lo >= 4 && hi >= 2 * lo, "AMQS-{f} spp {lo}..{hi}");
        let rmse = |r: &Value, k: &str| r[k].as_f64().unwrap();
        let q = rmse(a, "avg_rmse_mean") / rmse(m, "avg_rmse_mean");
        let qw = rmse(a, "worst_frame_rmse") / rmse(m, "worst_frame_rmse");
        eprintln!("AMQS-{f} / MQS-{f}: avg RMSE {q:.3}, worst frame {qw:.3}");
        assert!(
            q <= bound,
            "AMQS-{f}'s avg RMSE is {q:.3}× MQS-{f}'s (at most {bound}): {a} {m}"
        );
        assert!(
            qw < 1.0,
            "AMQS-{f}'s worst frame is {qw:.3}× MQS-{f}'s: {a} {m}"
        );
        amqs_over_mqs.push((f, q));
    }
    assert_eq!(mqs_nf["loss_factor"].as_f64(), Some(1.0));
    assert_eq!(mqs_nf["rejected_fraction"].as_f64(), Some(0.0));

    let results = json(&a.join("results.json"));
    for r in results["table2"].as_array().unwrap() {
        recount(r);
        assert_eq!(r["summary"]["clock"], "virtual");
        // No result is taken after the virtual deadline.
        assert!(r["summary"]["overshoot_s"].as_f64().unwrap() <= 1e-9);
        // Snapshots during the run: the error falls from the first to the last.
        let curve = r["curve"].as_array().unwrap();
        assert!(curve.len() >= 8, "{} snapshots", curve.len());
        let e = |i: usize| curve[i][1].as_f64().unwrap();
        assert!(e(curve.len() - 1) < e(0), "{}: RMSE did not fall", r["dir"]);
    }
    // ETPF under TF50: the frames of the first half have more samples than those of the second.
    let etpf_tf50 = results["table2"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["method"] == "etpf" && r["faults"] == "tf50")
        .unwrap();
    let spp: Vec<f64> = etpf_tf50["frame_mean_spp"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let half = |s: &[f64]| s.iter().sum::<f64>() / s.len() as f64;
    assert!(
        half(&spp[..3]) > 1.3 * half(&spp[3..]),
        "ETPF-TF50 frame spp {spp:?}"
    );

    for f in ["table2.md", "report.md"] {
        let t = std::fs::read_to_string(a.join(f)).unwrap();
        assert!(t.contains("| MQS | NF |"), "{f} lacks the table");
    }
    let report = std::fs::read_to_string(a.join("report.md")).unwrap();
    assert!(report.contains("gridlight-master experiment --frames 0..6"));
    // The command regenerates the run into whatever folder it is given.
    assert!(report.contains(" --out DIR\n"), "{report}");
    assert!(!report.contains(&a.display().to_string()), "{report}");
    assert!(report.contains("## Findings"));
    check_chart(&a, "rmse_per_frame", "MQS-NF");
    check_chart(&a, "count_vs_spp", "ETPF-TF50");
    check_chart(&a, "speed_accuracy", "ideal");
    check_chart(&a, "speed_accuracy", "AMQS-NF");
    // Where AMQS put its samples: the reference beside an spp heat map.
    let map = image::open(a.join("amqs_spp.png")).unwrap().to_rgb8();
    assert_eq!(map.dimensions(), (2 * 32 * 4 + 4, 24 * 4));
    assert!(report.contains("![](amqs_spp.png)"));
    // The report's finding on AMQS's goal carries the table's ratio, and one seed gives no verdict:
    // "not resolved", however far the ratio is from the goal.
    let findings = json(&a.join("findings.json"));
    for (f, q) in amqs_over_mqs {
        let name = f.to_uppercase();
        let claim = format!("AMQS-{name} at least 20 % below MQS-{name} (avg RMSE)");
        let line = report
            .lines()
            .find(|l| l.starts_with(&format!("- {claim}: ")))
            .unwrap_or_else(|| panic!("report.md has no finding on AMQS-{name}:\n{report}"));
        assert!(
            line.starts_with(&format!("- {claim}: **not resolved** — {q:.3} (95 % CI –) over 1 seed; seed 3: AMQS / MQS = {q:.3} ")),
            "the table says AMQS / MQS = {q:.3}, the report: {line}"
        );
        let found = findings
            .as_array()
            .unwrap()
            .iter()
            .find(|x| x["finding"] == claim.as_str())
            .unwrap_or_else(|| panic!("findings.json has no {claim}"));
        assert!(
            (found["ratio"].as_f64().unwrap() - q).abs() < 1e-9,
            "{found}"
        );
        assert_eq!(found["verdict"], "not resolved");
        assert_eq!(found["threshold"], 0.8);
        assert!(found["ci95"].is_null());
    }
}

/// Both samplers in one command: every run made with each, side by side in the table, the report
/// and the charts; independent samples, the paper's setting, also cost only their samples.
#[test]
fn both_samplers_run_side_by_side_with_the_nearest_reconstruction() {
    let _one = gridlight_tests::one_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("s");
    experiment(
        &out,
        &tmp.path().join("cache"),
        &[
            ("--methods", "mqs"),
            ("--faults", "nf,rf50"),
            ("--sampler", "owen-sobol,independent"),
            ("--reconstruction", "nearest"),
        ],
    );
    let rows = json(&out.join("table2.json"));
    let rows = rows.as_array().unwrap();
    let got: Vec<(&str, &str, &str)> = rows
        .iter()
        .map(|r| {
            assert_eq!(r["reconstruction"], "nearest", "{r}");
            (
                r["sampler"].as_str().unwrap(),
                r["method"].as_str().unwrap(),
                r["faults"].as_str().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        got,
        [
            ("owen-sobol", "mqs", "nf"),
            ("owen-sobol", "mqs", "rf50"),
            ("independent", "mqs", "nf"),
            ("independent", "mqs", "rf50"),
        ]
    );
    // The same deadline and grid: about the same samples, and low discrepancy pays at the same spp.
    let (sob, ind) = (&rows[0], &rows[2]);
    let spp = |r: &Value| r["mean_spp"].as_f64().unwrap();
    assert!((spp(sob) / spp(ind) - 1.0).abs() < 0.1, "{sob} {ind}");
    let rmse = |r: &Value| r["avg_rmse_mean"].as_f64().unwrap();
    assert!(
        rmse(ind) > 1.5 * rmse(sob),
        "independent {ind} vs Owen-Sobol {sob}"
    );
    for r in [&rows[1], &rows[3]] {
        let l = r["loss_factor"].as_f64().unwrap();
        assert!(l <= 1.3, "{r}");
    }
    let results = json(&out.join("results.json"));
    for r in results["table2"].as_array().unwrap() {
        recount(r);
        assert_eq!(r["summary"]["reconstruction"], "nearest");
        assert_eq!(r["summary"]["sampler"], r["sampler"]);
    }
    // Each run in its own folder.
    assert!(out.join("runs/mqs-rf50-independent/summary.json").is_file());
    assert!(out.join("runs/mqs-rf50-owen-sobol/summary.json").is_file());
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        report.contains("reconstruction of pixels without samples: nearest"),
        "{report}"
    );
    assert!(report.contains("[independent, reissue] "), "{report}");
    assert!(
        report.contains("What Owen-Sobol buys over independent samples, MQS-NF"),
        "{report}"
    );
    check_chart(&out, "speed_accuracy", "MQS-RF50 (indep.)");
}

/// Seeds, lost-work policies and reconstructions in one command: a row per configuration with every
/// seed's value and a 95 % interval; discarding lost work (the paper's MQS) leaves holes that spread
/// the pixels' spp and are never filled again, where re-issue keeps the plane flat; the nearest
/// reconstruction is measured from the same runs; findings.json carries each paired ratio over the
/// seeds with its interval and verdict.
#[test]
fn seeds_lost_work_and_reconstructions_pool_into_intervals() {
    let _one = gridlight_tests::one_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("s");
    experiment(
        &out,
        &tmp.path().join("cache"),
        &[
            ("--methods", "mqs,etpf"),
            ("--faults", "nf,rf50"),
            ("--seed", "-"),
            ("--seeds", "1..3"),
            ("--lost-work", "reissue,discard"),
            ("--reconstruction", "spatio-temporal,nearest"),
        ],
    );
    let rows = json(&out.join("table2.json"));
    let rows = rows.as_array().unwrap();
    // 2 methods × 2 faults × 2 policies × 2 reconstructions.
    assert_eq!(rows.len(), 16);
    let get = |m: &str, f: &str, l: &str, rec: &str| {
        rows.iter()
            .find(|r| {
                r["method"] == m
                    && r["faults"] == f
                    && r["lost_work"] == l
                    && r["reconstruction"] == rec
            })
            .unwrap_or_else(|| panic!("no row {m}-{f} {l} {rec}"))
    };
    let st = "spatio-temporal";
    for r in rows {
        assert_eq!(r["seeds"], serde_json::json!([1, 2, 3]), "{r}");
        let v: Vec<f64> = r["avg_rmse"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        assert_eq!(v.len(), 3);
        // Each seed its own samples: three different errors, their mean inside the interval.
        assert!(v[0] != v[1] && v[1] != v[2], "{r}");
        let mean = r["avg_rmse_mean"].as_f64().unwrap();
        assert!((mean - v.iter().sum::<f64>() / 3.0).abs() < 1e-12);
        let ci: Vec<f64> = r["avg_rmse_ci95"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        // Recomputed here from the per-seed values: mean ± t(0.975, 2 df) · s/√3.
        let (lo, hi) = t_interval(&v);
        assert!(
            (ci[0] - lo).abs() < 1e-12 && (ci[1] - hi).abs() < 1e-12,
            "{r}: {lo}..{hi}"
        );
    }
    let spp = |r: &Value, k: &str| r[k].as_f64().unwrap();
    let (keep, gone) = (
        get("mqs", "rf50", "reissue", st),
        get("mqs", "rf50", "discard", st),
    );
    // The same faults cost about the same samples either way...
    assert!(
        (spp(keep, "mean_spp") / spp(gone, "mean_spp") - 1.0).abs() < 0.15,
        "{keep} {gone}"
    );
    // ...but discarded holes spread the plane: re-issue stays within a few samples, discard does not.
    let spread = |r: &Value| r["max_spp"].as_u64().unwrap() - r["min_spp"].as_u64().unwrap();
    assert!(spread(keep) <= 4, "{keep}");
    assert!(spread(gone) > 2 * spread(keep).max(2), "{gone}");
    // Without faults the policy changes nothing: the same runs, the same numbers.
    assert_eq!(
        get("mqs", "nf", "reissue", st)["avg_rmse"],
        get("mqs", "nf", "discard", st)["avg_rmse"]
    );
    // The nearest reconstruction reconstructs the same samples: equal spp and, where no pixel lacks a
    // sample (a reconstruction fills only those), equal errors (its own are tested in `metrics`).
    let near = get("mqs", "rf50", "discard", "nearest");
    assert_eq!(near["mean_spp"], gone["mean_spp"]);
    assert!(gone["min_spp"].as_u64().unwrap() > 0, "{gone}");
    assert_eq!(near["avg_rmse"], gone["avg_rmse"]);
    // Every run's summary says its policy, and the discarding runs' outputs account for every sample.
    let results = json(&out.join("results.json"));
    for r in results["table2"].as_array().unwrap() {
        recount(r);
        assert_eq!(r["summary"]["lost_work"], r["lost_work"]);
    }
    assert!(out.join("runs/mqs-rf50-discard-s2/summary.json").is_file());
    let findings = json(&out.join("findings.json"));
    let findings = findings.as_array().unwrap();
    for f in findings {
        let mut keys: Vec<&str> = f.as_object().unwrap().keys().map(|k| k.as_str()).collect();
        keys.sort_unstable();
        for k in ["ci95", "finding", "ratio", "threshold", "verdict"] {
            assert!(keys.contains(&k), "{f} lacks {k}");
        }
        assert!(
            ["holds", "does not hold", "not resolved"].contains(&f["verdict"].as_str().unwrap()),
            "{f}"
        );
    }
    // The re-issue finding is a paired ratio over the three seeds, its interval around it.
    let lw = findings
        .iter()
        .find(|f| {
            f["finding"]
                .as_str()
                .unwrap()
                .starts_with("MQS-RF50 (owen-sobol, spatio-temporal): re-issuing lost work")
        })
        .expect("a re-issue finding");
    let (q, ci) = (lw["ratio"].as_f64().unwrap(), &lw["ci95"]);
    let per: Vec<f64> = lw["values"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    let k = |l: &str, i: usize| get("mqs", "rf50", l, st)["avg_rmse"][i].as_f64().unwrap();
    for (i, v) in per.iter().enumerate() {
        assert!(
            (v - k("reissue", i) / k("discard", i)).abs() < 1e-12,
            "{lw}"
        );
    }
    // Pooled on the log scale: the geometric mean, and the interval of the logs, recomputed here.
    let logs: Vec<f64> = per.iter().map(|v| v.ln()).collect();
    let (lo, hi) = t_interval(&logs);
    let g = (logs.iter().sum::<f64>() / 3.0).exp();
    assert!((q - g).abs() < 1e-12, "{lw}");
    assert!(
        (ci[0].as_f64().unwrap() - lo.exp()).abs() < 1e-12
            && (ci[1].as_f64().unwrap() - hi.exp()).abs() < 1e-12,
        "{lw}"
    );
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("## Table 1"), "{report}");
    assert!(report.contains("[owen-sobol, discard] "), "{report}");
    // No run left a pixel without a sample: the reconstructions are not compared (they cannot differ).
    assert!(
        !report.contains("What spatio-temporal reconstruction buys"),
        "{report}"
    );
}

/// The virtual clock replays samples from a tape instead of rendering them: the tables must be
/// exactly those rendering gives — byte for byte, under faults, discarded work and AMQS's uneven
/// visits — with a tape deep enough for nearly every job and with one so shallow that most jobs
/// reach past it and are rendered (the two mix).
#[test]
fn replayed_runs_give_exactly_the_tables_rendering_gives() {
    let _one = gridlight_tests::one_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("cache");
    let flags = [("--faults", "nf,rf50"), ("--lost-work", "reissue,discard")];
    let run = |name: &str, extra: &[(&'static str, &'static str)]| {
        let out = tmp.path().join(name);
        let set: Vec<(&str, &str)> = flags.iter().chain(extra).copied().collect();
        let log = experiment(&out, &cache, &set);
        (out, log)
    };
    let (taped, log) = run("taped", &[]);
    assert!(log.contains("rendering the sample tape"), "{log}");
    let (shallow, _) = run("shallow", &[("--tape-depth", "5")]);
    let (rendered, log) = run("rendered", &[("--no-tape", "")]);
    assert!(!log.contains("sample tape"), "{log}");
    for f in ["table2.json", "table2.csv", "findings.json"] {
        let want = std::fs::read(rendered.join(f)).unwrap();
        assert!(want.len() > 100, "{f}");
        assert_eq!(std::fs::read(taped.join(f)).unwrap(), want, "{f}: taped");
        assert_eq!(
            std::fs::read(shallow.join(f)).unwrap(),
            want,
            "{f}: shallow tape"
        );
    }
    let tally = |d: &Path| -> (u64, u64) {
        let r = json(&d.join("results.json"));
        r["table2"]
            .as_array()
            .unwrap()
            .iter()
            .fold((0, 0), |(a, b), x| {
                (
                    a + x["replayed_samples"].as_u64().unwrap(),
                    b + x["rendered_samples"].as_u64().unwrap(),
                )
            })
    };
    let (deep, deep_rendered) = tally(&taped);
    let (some, most) = tally(&shallow);
    // The default depth covers all but AMQS's deepest visits; 5 samples cover little of a 64-spp run.
    assert!(
        deep > 4 * deep_rendered,
        "{deep} replayed, {deep_rendered} rendered"
    );
    assert!(some > 0 && most > some, "{some} replayed, {most} rendered");
    assert_eq!(tally(&rendered), (0, 0));
}

/// The virtual clock counts in reference-worker seconds: a machine 1024× slower (the same reference
/// with its measured times × 1024, as a busy or old box would measure them) must give the same jobs
/// and the same tables. Before the virtual grid lifted the real master's absolute capacities (a 2 s
/// job target, 200 results/s of ingestion) the slow machine's runs were cut into other jobs.
#[test]
fn the_virtual_tables_do_not_depend_on_the_machines_speed() {
    let _one = gridlight_tests::one_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let fast = tmp.path().join("fast");
    let flags = [
        ("--methods", "mqs,etpf"),
        ("--faults", "nf,rf50"),
        ("--workers", "8"),
    ];
    let a = tmp.path().join("a");
    experiment(&a, &fast, &flags);
    // The same cache, every measured second × 1024 (a power of two: the scaled arithmetic stays exact).
    let slow = tmp.path().join("slow");
    let mut halves = 0;
    for e in walk(&fast) {
        let to = slow.join(e.strip_prefix(&fast).unwrap());
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        if e.file_name().unwrap() != "stats.json" {
            std::fs::copy(&e, &to).unwrap();
            continue;
        }
        let mut st = json(&e);
        let scale = |v: &mut Value| *v = (v.as_f64().unwrap() * 1024.0).into();
        scale(&mut st["seconds"]);
        for f in st["frames"].as_array_mut().unwrap() {
            scale(&mut f["seconds"]);
        }
        std::fs::write(&to, serde_json::to_vec(&st).unwrap()).unwrap();
        halves += 1;
    }
    assert_eq!(halves, 2, "the reference's two halves");
    let b = tmp.path().join("b");
    let log = experiment(&b, &slow, &flags);
    assert!(!log.contains("rendering half"), "{log}");
    for f in ["table2.json", "findings.json"] {
        let (x, y) = (json(&a.join(f)), json(&b.join(f)));
        assert!(x.to_string().len() > 100, "{f}");
        assert_eq!(x, y, "{f}: the slow machine's tables differ");
    }
    for r in json(&a.join("table2.json")).as_array().unwrap() {
        assert!(r["jobs"].as_f64().unwrap() >= 20.0, "{r}");
    }
}

/// Every file under `dir`.
fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

#[test]
fn stress_scenarios_finish_with_their_samples_accounted_for() {
    let _one = gridlight_tests::one_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("s");
    experiment(
        &out,
        &tmp.path().join("cache"),
        &[
            ("--stress", ""),
            ("--faults", "nf"),
            ("--methods", "mqs,etpf"),
        ],
    );
    let rows = json(&out.join("stress.json"));
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 12, "6 scenarios × 2 methods");
    let runs = json(&out.join("results.json"));
    let runs = runs["stress"].as_array().unwrap();
    assert_eq!(runs.len(), 12);
    for r in runs {
        recount(r);
    }
    for r in rows {
        assert!(r["overshoot_s"].as_f64().unwrap() <= 1e-9, "{r}");
    }
    let get = |sc: &str, m: &str| {
        rows.iter()
            .find(|r| r["scenario"] == sc && r["method"] == m)
            .unwrap_or_else(|| panic!("no {sc}/{m}"))
    };
    // Every worker gone at half time: MQS has refined every frame, ETPF has frames with nothing.
    assert_eq!(get("gone", "mqs")["frames_without_samples"], 0);
    assert!(
        get("gone", "etpf")["frames_without_samples"]
            .as_u64()
            .unwrap()
            >= 2
    );
    assert!(
        get("gone", "mqs")["avg_rmse"].as_f64().unwrap()
            < get("gone", "etpf")["avg_rmse"].as_f64().unwrap()
    );
    // Half a pass: most pixels reconstructed, yet every frame has an image.
    let short = get("short-deadline", "mqs");
    assert!(short["mean_spp"].as_f64().unwrap() < 1.0, "{short}");
    assert!(short["reconstructed_pixels"].as_u64().unwrap() > 0);
    assert!(short["avg_rmse"].as_f64().unwrap().is_finite());
    let md = std::fs::read_to_string(out.join("stress.md")).unwrap();
    assert!(md.contains("| gone | MQS |") && md.contains("| slow-worker | ETPF |"));
}

#[test]
fn bad_experiment_arguments_are_refused_clearly() {
    let tmp = tempfile::tempdir().unwrap();
    for (args, says) in [
        (vec!["--methods", "mqs,fifo"], "unknown method 'fifo'"),
        (vec!["--faults", "rf150"], "between 0 and 100"),
        (vec!["--deadline", "0%"], "percentage"),
        (
            vec!["--workers", "2", "--worker-speeds", "1"],
            "1 speeds for 2 workers",
        ),
        (
            vec!["--clock", "wall", "--stress"],
            "--stress runs on the simulated grid",
        ),
        (
            vec!["--sampler", "owen-sobol,sobol"],
            "unknown sampler 'sobol'",
        ),
        (
            vec!["--reconstruction", "bilinear"],
            "unknown reconstruction 'bilinear'",
        ),
        (vec!["--seeds", "5..2"], "the range 5..2 is empty"),
        (vec!["--seeds", "1,2,1"], "seed 1 is given twice"),
        (vec!["--seeds", "1..x"], "'x' is not a seed"),
        (
            vec!["--seed", "1", "--seeds", "1..2"],
            "cannot be used with",
        ),
        (
            vec!["--seeds", "1592590337"],
            "one of the reference's seeds",
        ),
        (
            vec!["--lost-work", "reissue,keep"],
            "unknown lost-work policy 'keep'",
        ),
        (vec!["--reference-spp", "1"], "at least 2"),
        (vec!["--tape-depth", "0"], "--tape-depth must be at least 1"),
        (
            vec!["--tape-depth", "8", "--no-tape"],
            "nothing is replayed",
        ),
    ] {
        let o = Command::new(bin("gridlight-master"))
            .arg("experiment")
            .args(&args)
            .arg("--out")
            .arg(tmp.path().join("x"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?} accepted");
        assert!(err.contains(says), "{args:?}: {err}");
    }
}

#[test]
fn the_wall_clock_grid_runs_real_workers_to_the_deadline() {
    let _one = gridlight_tests::one_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("w");
    experiment(
        &out,
        &tmp.path().join("cache"),
        &[
            ("--clock", "wall"),
            ("--methods", "mqs"),
            ("--faults", "nf"),
            ("--deadline", "8s"),
        ],
    );
    let results = json(&out.join("results.json"));
    let r = &results["table2"][0];
    assert_eq!(r["summary"]["clock"], "wall");
    recount(r);
    // The outputs are ready by the deadline, give or take 1 % of it.
    let over = r["summary"]["overshoot_s"].as_f64().unwrap();
    assert!(over <= 0.08, "outputs {over} s after the deadline");
    let rows = json(&out.join("table2.json"));
    assert_eq!(rows.as_array().unwrap().len(), 1);
    check_chart(&out, "speed_accuracy", "MQS-NF");
}
