//! End to end across processes on lavapipe: `gridlight-master` and `gridlight-worker` binaries render a
//! 12-frame Cornell animation against a deadline; the outputs are compared with a high-spp render of the
//! same frames; workers and the master are killed mid-run; a wrong token is refused.
//!
//! The tests share the machine's cores, so they run one at a time (a lock), and every figure they check
//! is a ratio or a count, never a speed.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use gridlight_frames::WorkerReport;
use gridlight_tests::{
    Exr, bin, check_counts, frame, free_port, serve_command, summary, worker_command,
};

const W: u32 = 32;
const H: u32 = 24;
const FRAMES: &str = "0..12";

fn rmse(a: &Exr, b: &Exr) -> f64 {
    gridlight_frames::rmse(&a.rgb(), &b.rgb())
}

fn render(out: &Path, spp: u32, seed: u32) {
    let st = Command::new(bin("gridlight-worker"))
        .arg("render")
        .args(size_args())
        .args([
            "--spp",
            &spp.to_string(),
            "--seed",
            &seed.to_string(),
            "--out",
        ])
        .arg(out)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
}

fn size_args() -> Vec<String> {
    [
        "--frames",
        FRAMES,
        "--width",
        &W.to_string(),
        "--height",
        &H.to_string(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

fn pooled(v: &[f64]) -> f64 {
    (v.iter().map(|e| e * e).sum::<f64>() / v.len() as f64).sqrt()
}

#[test]
fn mqs_and_etpf_under_rf50_land_in_their_rmse_band() {
    let _one = gridlight_tests::one_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let reference = tmp.path().join("ref");
    render(&reference, 256, 1);
    let deadline = 10.0;
    // MQS-NF's spread of pixel spp (max − min over every pixel of every frame, from the EXRs).
    let mut nf_spread = None;
    for (method, faults) in [("mqs", "nf"), ("mqs", "rf50"), ("etpf", "rf50")] {
        let out = tmp.path().join(format!("{method}-{faults}"));
        let t = Instant::now();
        let st = Command::new(bin("gridlight-master"))
            .arg("run")
            .args(size_args())
            .args([
                "--method",
                method,
                "--faults",
                faults,
                "--deadline",
                "10s",
                "--workers",
                "2",
                "--out",
            ])
            .arg(&out)
            .stdout(Stdio::null())
            .status()
            .unwrap();
        assert!(st.success(), "{method}/{faults}: master failed");
        let s = check_counts(&out);
        assert!(t.elapsed().as_secs_f64() < deadline + 20.0);
        let overshoot = s["overshoot_s"].as_f64().unwrap();
        assert!(
            overshoot <= 0.01 * deadline,
            "{method}: outputs {overshoot:.3} s after the deadline"
        );
        let spp: Vec<f64> = s["frame_mean_spp"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        // The calibration: a plain render at the run's mean spp, so the band barely depends on how
        // fast the error falls with spp (scrambled Sobol beats 1/√s by a margin that varies with s).
        // A pixel with s samples then has squared error k²(1/s + 1/256) against the 256-spp
        // reference (its own noise adds), k from the calibration's error e_c at c spp.
        let c = s["mean_spp"].as_f64().unwrap().round().max(1.0);
        let dir = tmp.path().join(format!("calib-{method}-{faults}"));
        render(&dir, c as u32, 2);
        let e_c: Vec<f64> = (0..12)
            .map(|f| rmse(&frame(&dir, f), &frame(&reference, f)))
            .collect();
        // The band is judged on the pixels that hold samples, each at its own spp: a pixel with s
        // samples is expected to have k²(1/s + 1/256) squared error (k from the calibration), so a
        // frame's expected RMSE is k·√(mean over its sampled pixels of 1/s + 1/256). That holds for
        // MQS's even plane and for ETPF's uneven frames alike — a slice cut short by the workers'
        // start-up or by the end of the run, or half lost to rejections, covers part of its frame
        // at whatever spp its jobs reached. Unsampled pixels are reconstruction, not samples: left
        // out (their accounting is the ledger's, below). A frame with under half its pixels sampled
        // is left out whole (ETPF under RF50 loses a whole slice when every job of it is
        // rejected: seen 4 frames of 12, with ~3 jobs a slice).
        let k = |f: usize| e_c[f] / (1.0 / c + 1.0 / 256.0).sqrt();
        let plane = (W * H) as usize;
        let (mut sampled, mut got, mut want) = (Vec::new(), Vec::new(), Vec::new());
        for f in 0..12usize {
            let (o, r) = (frame(&out, f as u32), frame(&reference, f as u32));
            let n = &o.channels["spp"];
            let px: Vec<usize> = (0..plane).filter(|&i| n[i] >= 1.0).collect();
            if px.len() * 2 < plane {
                continue;
            }
            let se: f64 = px
                .iter()
                .flat_map(|&i| {
                    ["R", "G", "B"].map(|ch| (o.channels[ch][i] - r.channels[ch][i]) as f64)
                })
                .map(|d| d * d)
                .sum();
            got.push((se / (3 * px.len()) as f64).sqrt());
            let inv: f64 = px.iter().map(|&i| 1.0 / n[i] as f64 + 1.0 / 256.0).sum();
            want.push(k(f) * (inv / px.len() as f64).sqrt());
            sampled.push(f);
        }
        if faults == "nf" {
            assert_eq!(
                sampled.len(),
                12,
                "{method}: a frame got no samples without faults"
            );
        }
        // MQS spreads every job over all frames: none is lost. ETPF under RF50 loses a slice (or
        // most of it) with probability about ¼–0.3 (two or three jobs, each rejected with ½), and
        // its first one to the start-up: fewer than 3 of 12 left is under 1 in 10⁴ runs.
        let least = if method == "mqs" { 12 } else { 3 };
        assert!(
            sampled.len() >= least,
            "{method}/{faults}: only {} frames sampled",
            sampled.len()
        );
        let ratios: Vec<f64> = got.iter().zip(&want).map(|(g, w)| g / w).collect();
        let ratio = pooled(&got) / pooled(&want);
        eprintln!(
            "{method}/{faults}: mean spp per frame {spp:.1?}, RMSE / expected {ratios:.2?}, pooled {ratio:.3}"
        );
        // Without faults every pixel holds the first s samples of its scrambled Sobol sequence, like a
        // plain render: the pooled RMSE matches within ±30 %, each frame within a factor of two.
        // Rejected jobs are handed out again, so under RF50 the pixels' sequences stay contiguous
        // too, apart from what was still in flight at the end: measured 1.09–1.19 in two runs (before
        // the re-issue, when each rejection punched holes into the sequences, 1.1–1.8 and once 2.9).
        let (pooled_band, frame_band) = if faults == "nf" {
            (0.7..1.3, 0.5..2.0)
        } else {
            // Per frame: a few hundred pixels and a handful of jobs (measured up to 1.8).
            (0.7..1.7, 0.4..5.0)
        };
        // Per pixel, from the outputs' spp channel and the run's work ledger, for both methods:
        // every pixel holds exactly the work handed out to it less what was still outstanding at
        // the end (lost or rejected and not yet handed out again, or in flight) — no holes, nothing
        // twice. (ETPF's walk is each frame's own: the ledger's pieces name the frame.)
        let l = gridlight_tests::ledger_accounting(&out);
        assert_eq!(
            l.short(),
            0,
            "{method}/{faults}: samples handed out that are neither outstanding nor in the EXRs"
        );
        if faults == "rf50" {
            assert!(
                l.reissued > 0,
                "{method}/{faults}: nothing re-issued under RF50"
            );
        }
        if method == "mqs" {
            // What was handed out is as flat under RF50 as without faults.
            let spread = |v: &[u64]| v.iter().max().unwrap() - v.iter().min().unwrap();
            let (lo, hi) = (l.spp.iter().min().unwrap(), l.spp.iter().max().unwrap());
            eprintln!(
                "{method}/{faults}: pixel spp {lo}..{hi}, handed out spread {}, outstanding at the end {} samples ({} re-issues)",
                spread(&l.handed),
                l.outstanding.iter().sum::<u64>(),
                l.reissued
            );
            match faults {
                "nf" => nf_spread = Some(spread(&l.handed)),
                _ => {
                    let nf = nf_spread.expect("MQS-NF ran first");
                    // The walk hands out the same under faults: lost work goes out again, never
                    // new work in its place (holes punched at random would spread ~±3σ = ±24 passes).
                    assert!(
                        spread(&l.handed) <= nf + 2,
                        "{method}/{faults}: handed-out spread {} against NF's {nf}",
                        spread(&l.handed)
                    );
                }
            }
            // Lost work comes back ahead of new work, so MQS's plane stays as flat under RF50 as
            // without faults: every frame's mean spp within 2 % of every other's (measured 0.1 %).
            let (lo, hi) = spp
                .iter()
                .fold((f64::MAX, 0.0f64), |(l, h), &x| (l.min(x), h.max(x)));
            assert!(
                hi <= lo * 1.02,
                "{method}/{faults}: frame mean spp from {lo:.1} to {hi:.1}"
            );
        }
        assert!(
            pooled_band.contains(&ratio),
            "{method}/{faults}: pooled RMSE ratio {ratio:.3}"
        );
        assert!(
            ratios.iter().all(|r| frame_band.contains(r)),
            "{method}/{faults}: {ratios:.2?}"
        );
        if faults == "rf50" {
            let (a, r) = (
                s["samples_accepted"].as_f64().unwrap(),
                s["samples_rejected"].as_f64().unwrap(),
            );
            // Each result is rejected with probability ½, whatever its size: count results, not
            // samples (ETPF's few multi-pass jobs make the sample-weighted fraction swing widely —
            // this check, on samples with a ±0.1 band, failed once in a few dozen runs).
            let (mut acc, mut rej) = (0u64, 0u64);
            for e in std::fs::read_dir(out.join("logs")).unwrap() {
                let log = std::fs::read_to_string(e.unwrap().path()).unwrap();
                let line = log
                    .lines()
                    .find(|l| l.contains("results sent:"))
                    .unwrap_or_else(|| panic!("no tally in a worker log: {log}"));
                let num = |after: &str| -> u64 {
                    let rest = &line[line.find(after).unwrap() + after.len()..];
                    rest.split_whitespace().next().unwrap().parse().unwrap()
                };
                acc += num("results sent: ");
                rej += num("accepted, ");
            }
            let n = (acc + rej) as f64;
            let band = 4.0 * (0.25 / n).sqrt(); // four standard deviations of Bin(n, ½) / n
            let jobs = rej as f64 / n;
            eprintln!(
                "{method}/rf50: {rej} of {n} results rejected ({jobs:.3}, band ±{band:.3}); samples {:.3}",
                r / (a + r)
            );
            assert!(
                (jobs - 0.5).abs() <= band,
                "RF50 rejected {rej} of {n} results"
            );
            assert!(
                (0.25..0.75).contains(&(r / (a + r))),
                "RF50 rejected {:.3} of the samples",
                r / (a + r)
            );
            if method == "mqs" {
                // MQS's jobs are alike in size: the samples follow the results (RF25 or RF75 would
                // land well outside).
                assert!(
                    (r / (a + r) - 0.5).abs() <= band + 0.05,
                    "MQS-RF50 rejected {:.3} of the samples",
                    r / (a + r)
                );
            }
        }
    }
}

fn serve(port: u16, token: &Path, out: &Path, resume: bool, deadline: &str) -> Child {
    serve_method(port, token, out, resume, deadline, "mqs")
}

fn serve_method(
    port: u16,
    token: &Path,
    out: &Path,
    resume: bool,
    deadline: &str,
    method: &str,
) -> Child {
    let mut args: Vec<String> = if resume {
        vec!["--resume".into()]
    } else {
        let mut a = size_args();
        a.extend([
            "--deadline".into(),
            deadline.into(),
            "--method".into(),
            method.into(),
        ]);
        a
    };
    args.push(format!("--listen=127.0.0.1:{port}"));
    serve_command(
        token,
        out,
        &args.iter().map(String::as_str).collect::<Vec<_>>(),
    )
    .stderr(Stdio::null())
    .spawn()
    .unwrap()
}

fn worker(port: u16, token: &Path, log: &Path) -> Child {
    worker_command(
        &format!("http://127.0.0.1:{port}"),
        token,
        &log.parent().unwrap().join("cache"),
    )
    .arg("--report")
    .arg(log.with_extension("json"))
    .stderr(std::fs::File::create(log).unwrap())
    .spawn()
    .unwrap()
}

fn wait(c: &mut Child, limit: Duration) -> std::process::ExitStatus {
    let t = Instant::now();
    loop {
        if let Some(st) = c.try_wait().unwrap() {
            return st;
        }
        if t.elapsed() > limit {
            let _ = c.kill();
            panic!("process still running after {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn killed_worker_and_killed_master_lose_nothing_twice() {
    let _one = gridlight_tests::one_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let token = tmp.path().join("token");
    std::fs::write(&token, "e2e-secret-token\n").unwrap();
    let out = tmp.path().join("out");
    let port = free_port();
    let started = Instant::now();
    let mut master = serve(port, &token, &out, false, "20s");
    let logs: Vec<PathBuf> = (0..2)
        .map(|i| tmp.path().join(format!("w{i}.log")))
        .collect();
    let mut w0 = worker(port, &token, &logs[0]);
    let mut w1 = worker(port, &token, &logs[1]);
    std::thread::sleep(Duration::from_secs(5));
    w0.kill().unwrap(); // SIGKILL, mid-job
    w0.wait().unwrap();
    std::thread::sleep(Duration::from_secs(2));
    master.kill().unwrap(); // SIGKILL: no outputs, store not closed
    master.wait().unwrap();
    assert!(!out.join("summary.json").exists());
    std::thread::sleep(Duration::from_millis(500));
    let mut master = serve(port, &token, &out, true, "");
    let st = wait(&mut master, Duration::from_secs(40));
    assert!(st.success(), "resumed master failed: {st}");
    let wall = started.elapsed().as_secs_f64();
    assert!(
        wait(&mut w1, Duration::from_secs(15)).success(),
        "the surviving worker did not exit 0"
    );
    let s = check_counts(&out);
    // The deadline is absolute and survived the restart.
    assert_eq!(s["deadline_s"].as_f64().unwrap(), 20.0);
    let overshoot = s["overshoot_s"].as_f64().unwrap();
    assert!(
        overshoot <= 0.2,
        "outputs {overshoot:.3} s after the deadline"
    );
    assert!(
        wall < 20.0 + 5.0,
        "the run took {wall:.1} s for a 20 s deadline"
    );
    assert!(s["mean_spp"].as_f64().unwrap() >= 1.0);
    let report = WorkerReport::read(&logs[1].with_extension("json")).unwrap();
    assert!(
        report.registrations.len() >= 2 && report.finished,
        "the worker did not re-register and finish: {report:?}"
    );
}

/// Adaptive MQS end to end: a master killed mid-run resumes it from the store (each pixel goes on from
/// the samples it holds), the deadline holds, the accounting holds (spp sum = samples accepted, no
/// pixel above the rounds handed out), every pixel has at least the floor of 4 visits, and the
/// samples are uneven — AMQS put several times more in some pixels than in others.
#[test]
fn an_adaptive_run_resumes_after_a_killed_master_with_its_accounting() {
    let _one = gridlight_tests::one_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let token = tmp.path().join("token");
    std::fs::write(&token, "e2e-secret-token\n").unwrap();
    let out = tmp.path().join("out");
    let port = free_port();
    let mut master = serve_method(port, &token, &out, false, "20s", "amqs");
    let logs: Vec<PathBuf> = (0..2)
        .map(|i| tmp.path().join(format!("w{i}.log")))
        .collect();
    let mut workers: Vec<Child> = logs.iter().map(|l| worker(port, &token, l)).collect();
    std::thread::sleep(Duration::from_secs(9));
    master.kill().unwrap();
    master.wait().unwrap();
    assert!(!out.join("summary.json").exists());
    // The counts the killed master left, read from a copy of its store before the resume touches it.
    let before = {
        let copy = tmp.path().join("killed.store");
        std::fs::copy(out.join("run.store"), &copy).unwrap();
        let store =
            gridlight_master::store::Store::open(&copy).expect("the killed master's store opens");
        (0..12u32)
            .flat_map(|f| store.snapshot(f).spp)
            .collect::<Vec<u32>>()
    };
    assert!(
        before.iter().all(|&n| n >= 1),
        "9 s into a 20 s run every pixel has a sample (the floor's first round)"
    );
    std::thread::sleep(Duration::from_millis(500));
    let mut master = serve_method(port, &token, &out, true, "", "amqs");
    let st = wait(&mut master, Duration::from_secs(40));
    assert!(st.success(), "resumed master failed: {st}");
    for w in &mut workers {
        assert!(
            wait(w, Duration::from_secs(15)).success(),
            "a worker did not exit 0"
        );
    }
    let s = check_counts(&out);
    assert_eq!(s["method"], "amqs");
    // Both workers registered again with the resumed master.
    assert!(s["workers_seen"].as_u64().unwrap() >= 2, "{s}");
    assert!(s["overshoot_s"].as_f64().unwrap() <= 0.2, "{s}");
    let (min, mean, max) = (
        s["min_spp"].as_f64().unwrap(),
        s["mean_spp"].as_f64().unwrap(),
        s["max_spp"].as_f64().unwrap(),
    );
    assert!(min >= 4.0, "a pixel has {min} spp, below the floor of 4");
    assert!(
        max >= 2.0 * min && max > 1.5 * mean,
        "spp {min}..{max} (mean {mean:.1}): not adaptive"
    );
    // Nothing the killed master had written was taken back, and the resumed one added samples.
    let after: Vec<u32> = (0..12u32)
        .flat_map(|f| {
            frame(&out, f).channels["spp"]
                .iter()
                .map(|&n| n as u32)
                .collect::<Vec<_>>()
        })
        .collect();
    assert!(
        before.iter().zip(&after).all(|(b, a)| a >= b),
        "a pixel holds fewer samples after the resume than the killed master had written"
    );
    let added: u64 = after.iter().zip(&before).map(|(a, b)| (a - b) as u64).sum();
    assert!(added > 0, "the resumed master added no samples");
    // The render-prefix oracle: a pixel with n samples holds exactly samples 0..n of its own
    // sequence — equal to a plain `render --spp n` of it — across the kill and the resume (each
    // pixel went on from the count the store held; a lost result is re-rendered as the pixel's
    // sequence goes on, never left as a hole, and nothing is counted twice).
    let compared = prefix_oracle(tmp.path(), &out, &after, 6);
    assert!(
        compared >= 200,
        "only {compared} pixels compared with their renders"
    );
}

/// Compares the pixels of `out` (spp per pixel `spp`, frame-major over the 12 frames) with plain
/// renders at their own spp, for the `k` commonest values of spp and the largest: returns how many
/// pixels were compared, panicking at the first that differs by more than f32 rounding of its sum.
fn prefix_oracle(tmp: &Path, out: &Path, spp: &[u32], k: usize) -> usize {
    let mut counts = std::collections::BTreeMap::<u32, usize>::new();
    for &n in spp {
        *counts.entry(n).or_default() += 1;
    }
    let mut common: Vec<(u32, usize)> = counts.iter().map(|(&n, &c)| (n, c)).collect();
    common.sort_by_key(|&(n, c)| (std::cmp::Reverse(c), n));
    let mut ns: Vec<u32> = common.iter().take(k).map(|&(n, _)| n).collect();
    ns.push(*counts.keys().last().unwrap());
    ns.sort_unstable();
    ns.dedup();
    let plane = (W * H) as usize;
    let frames: Vec<Exr> = (0..12).map(|f| frame(out, f)).collect();
    let mut compared = 0;
    for n in ns {
        let dir = tmp.join(format!("prefix-{n}"));
        render(&dir, n, 0);
        for f in 0..12u32 {
            let r = frame(&dir, f);
            let g = &frames[f as usize];
            for i in 0..plane {
                if spp[f as usize * plane + i] != n {
                    continue;
                }
                for c in ["R", "G", "B"] {
                    let (gv, rv) = (g.channels[c][i], r.channels[c][i]);
                    let tol = 1e-5 * rv.abs().max(1e-3) * n as f32;
                    assert!(
                        (gv - rv).abs() <= tol,
                        "frame {f} pixel {i} channel {c} at {n} spp: run {gv}, render {rv} — not the pixel's first {n} samples"
                    );
                }
                compared += 1;
            }
        }
    }
    compared
}

#[test]
fn wrong_or_missing_token_is_refused() {
    let _one = gridlight_tests::one_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let (good, bad) = (tmp.path().join("good"), tmp.path().join("bad"));
    std::fs::write(&good, "the-right-token").unwrap();
    std::fs::write(&bad, "not-the-right-token").unwrap();
    let port = free_port();
    let mut master = serve(port, &good, &tmp.path().join("out"), false, "6s");
    std::thread::sleep(Duration::from_millis(500));
    let o = Command::new(bin("gridlight-worker"))
        .args([
            "connect",
            "--master",
            &format!("http://127.0.0.1:{port}"),
            "--token-file",
        ])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("unauthenticated"), "{err}");
    assert!(
        !err.contains("the-right-token") && !err.contains("not-the-right-token"),
        "token printed"
    );
    let o = Command::new(bin("gridlight-worker"))
        .args(["connect", "--master", &format!("http://127.0.0.1:{port}")])
        .env_remove("GRIDLIGHT_TOKEN")
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("no token"));
    assert!(wait(&mut master, Duration::from_secs(20)).success());
    assert_eq!(summary(&tmp.path().join("out"))["samples_accepted"], 0);
}

/// A sample's value does not depend on who carried it: a grid run (MQS without faults, one pass a sample,
/// frames 2..5 so that the run's range does not start at 0) holds in every pixel the mean of that pixel's
/// first n samples, which `gridlight-worker render` of frame 3 alone at n spp computes too. The store
/// adds results in arrival order, the renderer in sample order: equal to f32 rounding, where another
/// seed differs by the noise (≈10 %).
#[test]
fn a_grid_job_and_a_render_of_one_frame_give_the_same_samples() {
    let _one = gridlight_tests::one_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("grid");
    let size = ["--width", "16", "--height", "12", "--seed", "5"];
    let st = Command::new(bin("gridlight-master"))
        .args([
            "run", "--frames", "2..5", "--method", "mqs", "--faults", "nf",
        ])
        .args(size)
        .args(["--deadline", "8s", "--workers", "1", "--out"])
        .arg(&out)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    check_counts(&out);
    let grid = frame(&out, 3);
    let spp = &grid.channels["spp"];
    let lo = spp.iter().cloned().fold(f32::INFINITY, f32::min) as u32;
    let hi = spp.iter().cloned().fold(0.0f32, f32::max) as u32;
    assert!(lo >= 2 && hi <= lo + 1, "MQS-NF spp {lo}..{hi}");
    let mut compared = 0;
    for n in lo..=hi {
        let dir = tmp.path().join(format!("render-{n}"));
        let st = Command::new(bin("gridlight-worker"))
            .args(["render", "--frames", "3..4"])
            .args(size)
            .args(["--spp", &n.to_string(), "--out"])
            .arg(&dir)
            .stdout(Stdio::null())
            .status()
            .unwrap();
        assert!(st.success());
        let r = frame(&dir, 3);
        for c in ["R", "G", "B"] {
            for (i, (&g, &v)) in grid.channels[c].iter().zip(&r.channels[c]).enumerate() {
                if spp[i] as u32 != n {
                    continue;
                }
                let tol = 1e-5 * v.abs().max(1e-3) * n as f32;
                assert!(
                    (g - v).abs() <= tol,
                    "pixel {i} channel {c} at {n} spp: grid {g}, render {v}"
                );
                compared += 1;
            }
        }
    }
    assert_eq!(compared, 3 * 16 * 12, "every pixel compared once");
}
