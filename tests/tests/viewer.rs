//! The viewer's real window under Xvfb (lavapipe draws it): finished outputs open and `--screenshot`
//! shows the frame asked for; a live run's frame visibly refines between two screenshots;
//! `gridlight-master run --view` opens the viewer on its own run. Bad input fails before a window opens.
//!
//! Needs `xvfb-run` (scripts/setup.sh installs it). Tests run one at a time: they share two cores
//! with a worker, and `xvfb-run -a` picks displays racily.

use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use gridlight_tests::{bin, free_port, serve_command, worker_command};

fn lock() -> std::sync::MutexGuard<'static, ()> {
    gridlight_tests::one_at_a_time()
}

/// `cmd` under a fresh X server, waited for with a limit.
fn under_x(cmd: &mut Command, limit: Duration) -> Output {
    assert!(
        Path::new("/usr/bin/xvfb-run").exists(),
        "xvfb-run is missing: run scripts/setup.sh (it installs xvfb)"
    );
    let prog = cmd.get_program().to_owned();
    let args: Vec<_> = cmd.get_args().map(|a| a.to_owned()).collect();
    let mut x = Command::new("/usr/bin/xvfb-run");
    x.args(["-a", "-s", "-screen 0 1400x900x24"])
        .arg(prog)
        .args(args);
    for (k, v) in cmd.get_envs() {
        match v {
            Some(v) => x.env(k, v),
            None => x.env_remove(k),
        };
    }
    let child = x
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id();
    let done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let d = done.clone();
    std::thread::spawn(move || {
        let t = Instant::now();
        while t.elapsed() < limit {
            if d.load(std::sync::atomic::Ordering::SeqCst) {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = Command::new("kill").arg(pid.to_string()).status();
    });
    let out = child.wait_with_output().unwrap();
    done.store(true, std::sync::atomic::Ordering::SeqCst);
    out
}

fn run_outputs(out: &Path, frames: &str, w: u32, h: u32, deadline: &str) {
    let st = Command::new(bin("gridlight-master"))
        .args(["run", "--frames", frames, "--width", &w.to_string()])
        .args([
            "--height",
            &h.to_string(),
            "--deadline",
            deadline,
            "--workers",
            "1",
        ])
        .arg("--out")
        .arg(out)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success(), "the run failed");
}

struct Shot {
    image: image::RgbaImage,
    meta: serde_json::Value,
}

impl Shot {
    fn read(png: &Path) -> Shot {
        let image = image::open(png)
            .unwrap_or_else(|e| panic!("{}: {e}", png.display()))
            .to_rgba8();
        let meta =
            serde_json::from_slice(&std::fs::read(png.with_extension("json")).unwrap()).unwrap();
        Shot { image, meta }
    }

    /// The frame's image as drawn, cut out of the window and resampled to `w`×`h` luminance.
    fn frame_luma(&self, w: u32, h: u32) -> Vec<f64> {
        let r: Vec<f64> = self.meta["image_rect"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let (x0, y0) = (r[0].ceil() as u32, r[1].ceil() as u32);
        let (cw, ch) = (
            (r[2] - r[0]).floor() as u32 - 1,
            (r[3] - r[1]).floor() as u32 - 1,
        );
        assert!(cw > 100 && ch > 75, "image drawn at {cw}x{ch}");
        let crop = image::imageops::crop_imm(&self.image, x0, y0, cw, ch).to_image();
        let small = image::imageops::resize(&crop, w, h, image::imageops::FilterType::Triangle);
        small.pixels().map(luma).collect()
    }
}

fn luma(p: &image::Rgba<u8>) -> f64 {
    0.2126 * p[0] as f64 + 0.7152 * p[1] as f64 + 0.0722 * p[2] as f64
}

fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let cov: f64 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = a.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = b.iter().map(|y| (y - mb).powi(2)).sum();
    cov / (va * vb).sqrt()
}

fn rms_diff(a: &[f64], b: &[f64]) -> f64 {
    (a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / a.len() as f64).sqrt()
}

fn distinct_colours(img: &image::RgbaImage) -> usize {
    let mut s: Vec<[u8; 4]> = img.pixels().map(|p| p.0).collect();
    s.sort_unstable();
    s.dedup();
    s.len()
}

fn viewer_shot(args: &[&str], shot: &Path) -> Output {
    let out = under_x(
        Command::new(bin("gridlight-viewer"))
            .args(args)
            .arg("--screenshot")
            .arg(shot),
        Duration::from_secs(120),
    );
    assert!(
        out.status.success(),
        "viewer failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

#[test]
fn finished_outputs_open_and_the_screenshot_shows_the_frame_asked_for() {
    let _g = lock();
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("out");
    run_outputs(&out, "0..4", 64, 48, "6s");
    let png = d.path().join("shot.png");
    viewer_shot(&["--open", out.to_str().unwrap(), "--frame", "2"], &png);
    let s = Shot::read(&png);
    assert_eq!(s.meta["frame"], 2);
    assert_eq!(s.meta["source"], "outputs");
    assert_eq!(s.meta["image_size"], serde_json::json!([64, 48]));
    let (w, h) = s.image.dimensions();
    assert!(w >= 1000 && h >= 600, "window {w}x{h}");
    // A whole window (panels, plots, text, the image): far more than a blank or one-colour window.
    let n = distinct_colours(&s.image);
    assert!(n > 300, "only {n} colours in the screenshot");
    // The picture drawn is frame 2: its structure matches the run's own PNG of that frame (the
    // viewer tonemaps differently, so compare luminance by correlation, not value).
    let own = image::open(out.join("frame_0002.png")).unwrap().to_rgba8();
    let own: Vec<f64> = own.pixels().map(luma).collect();
    let shown = s.frame_luma(64, 48);
    let c = correlation(&shown, &own);
    eprintln!("colours {n}, correlation with frame 2: {c:.3}");
    assert!(c > 0.9, "the image drawn correlates {c:.3} with frame 2");
    // Its spp view is another picture of the same frame.
    let png2 = d.path().join("spp.png");
    viewer_shot(
        &[
            "--open",
            out.to_str().unwrap(),
            "--frame",
            "2",
            "--view",
            "spp",
        ],
        &png2,
    );
    let t = Shot::read(&png2);
    assert_eq!(t.meta["view"], "spp");
    let c2 = correlation(&t.frame_luma(64, 48), &own);
    eprintln!("spp view's correlation with frame 2: {c2:.3}");
    assert!(
        c2 < 0.8,
        "the spp view looks like the colour view ({c2:.3})"
    );
}

#[test]
fn bad_input_is_refused_before_a_window_opens() {
    let _g = lock();
    let d = tempfile::tempdir().unwrap();
    let v = |args: &[&str]| {
        let o = Command::new(bin("gridlight-viewer"))
            .args(args)
            .env_remove("DISPLAY")
            .env_remove("WAYLAND_DISPLAY")
            .output()
            .unwrap();
        assert!(!o.status.success(), "{args:?} was accepted");
        String::from_utf8_lossy(&o.stderr).to_string()
    };
    let missing = d.path().join("nothing");
    let e = v(&["--open", missing.to_str().unwrap()]);
    assert!(e.contains("summary.json"), "{e}");
    let e = v(&["--master", "127.0.0.1:1"]);
    assert!(e.contains("expected http://"), "{e}");
    let e = v(&[
        "--master",
        "http://127.0.0.1:1",
        "--token-file",
        missing.to_str().unwrap(),
    ]);
    assert!(e.contains("nothing"), "{e}");
    let e = v(&["--open", ".", "--view", "sideways"]);
    assert!(e.contains("one of colour, spp, mask, error"), "{e}");
    let e = v(&["--open", ".", "--reference", missing.to_str().unwrap()]);
    assert!(e.contains("no such folder or EXR"), "{e}");
    let e = v(&[]);
    assert!(e.contains("--master") && e.contains("--open"), "{e}");
}

#[test]
fn a_frame_outside_the_run_fails_the_screenshot_with_a_message() {
    let _g = lock();
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("out");
    run_outputs(&out, "0..2", 32, 24, "3s");
    let png = d.path().join("shot.png");
    let o = under_x(
        Command::new(bin("gridlight-viewer"))
            .args([
                "--open",
                out.to_str().unwrap(),
                "--frame",
                "7",
                "--screenshot",
            ])
            .arg(&png),
        Duration::from_secs(60),
    );
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("--frame 7 is outside the run's frames 0..2"),
        "{e}"
    );
    assert!(!png.exists());
}

#[test]
fn a_live_frame_refines_between_two_screenshots() {
    let _g = lock();
    let d = tempfile::tempdir().unwrap();
    let token = d.path().join("token");
    std::fs::write(&token, "viewer-test-token-0123456789").unwrap();
    let port = free_port();
    let out = d.path().join("out");
    let (w, h) = (128u32, 96u32);
    let (width, height) = (format!("--width={w}"), format!("--height={h}"));
    let listen = format!("--listen=127.0.0.1:{port}");
    let mut master = serve_command(
        &token,
        &out,
        &["--frames=0..6", &width, &height, "--deadline=24s", &listen],
    )
    .stderr(Stdio::null())
    .spawn()
    .unwrap();
    let url = format!("http://127.0.0.1:{port}");
    let mut worker = worker_command(&url, &token, &d.path().join("cache"))
        .spawn()
        .unwrap();
    let started = Instant::now();
    let live = |name: &str| {
        let png = d.path().join(name);
        viewer_shot(
            &[
                "--master",
                &url,
                "--token-file",
                token.to_str().unwrap(),
                "--frame",
                "3",
            ],
            &png,
        );
        Shot::read(&png)
    };
    // Early: a few samples per pixel.
    while started.elapsed() < Duration::from_secs(4) {
        std::thread::sleep(Duration::from_millis(100));
    }
    let early = live("early.png");
    while started.elapsed() < Duration::from_secs(16) {
        std::thread::sleep(Duration::from_millis(100));
    }
    let late = live("late.png");
    let st = master.wait().unwrap();
    let _ = worker.wait();
    assert!(st.success(), "the master failed");
    for s in [&early, &late] {
        assert_eq!(s.meta["source"], "live");
        assert_eq!(s.meta["frame"], 3);
        assert_eq!(s.meta["finished"], false, "the run should still be going");
    }
    let (e, l) = (
        early.meta["mean_spp"].as_f64().unwrap(),
        late.meta["mean_spp"].as_f64().unwrap(),
    );
    assert!(e > 0.0 && l > 1.5 * e, "mean spp {e} then {l}");
    assert!(
        late.meta["samples_accepted"].as_u64() > early.meta["samples_accepted"].as_u64(),
        "no samples arrived between the screenshots"
    );
    // Refinement, as a picture: the later screenshot's image is nearer the finished frame.
    let fin = d.path().join("final.png");
    viewer_shot(&["--open", out.to_str().unwrap(), "--frame", "3"], &fin);
    let fin = Shot::read(&fin);
    let (a, b, f) = (
        early.frame_luma(w, h),
        late.frame_luma(w, h),
        fin.frame_luma(w, h),
    );
    let (de, dl) = (rms_diff(&a, &f), rms_diff(&b, &f));
    eprintln!("mean spp {e:.2} then {l:.2}; distance to the finished frame {de:.2} then {dl:.2}");
    assert!(
        dl < 0.8 * de,
        "distance to the finished frame: early {de:.2}, late {dl:.2} (of 255)"
    );
}

/// The viewer's estimate colour scale (viewer/src/view.rs `heat`, the legend's "black 0 → yellow"):
/// `t` in [0, 1] through five stops, linear between them. The oracle the estimate view is read against.
fn heat(t: f32) -> [u8; 3] {
    const STOPS: [[f32; 3]; 5] = [
        [68.0, 1.0, 84.0],
        [59.0, 82.0, 139.0],
        [33.0, 145.0, 140.0],
        [94.0, 201.0, 98.0],
        [253.0, 231.0, 37.0],
    ];
    let t = t.clamp(0.0, 1.0) * 4.0;
    let i = (t.floor() as usize).min(3);
    let f = t - i as f32;
    [0, 1, 2].map(|c| (STOPS[i][c] + (STOPS[i + 1][c] - STOPS[i][c]) * f).round() as u8)
}

/// A live AMQS run: the viewer's "estimate" view draws, pixel for pixel, the store's estimated standard
/// error of each pixel's mean luminance (σ̂/√N from its records); the run panel's estimated RMSE is
/// the store's; and the frame's estimated RMSE lies within a stated factor of its true error against a
/// 512-spp reference.
///
/// The worker is stopped before the screenshot, so the store the run leaves behind holds exactly the
/// samples the viewer was shown (the master goes on to its deadline with nothing coming in).
#[test]
fn a_live_adaptive_run_shows_where_the_error_is() {
    let _g = lock();
    let d = tempfile::tempdir().unwrap();
    let token = d.path().join("token");
    std::fs::write(&token, "viewer-test-token-0123456789").unwrap();
    let port = free_port();
    let out = d.path().join("out");
    let listen = format!("--listen=127.0.0.1:{port}");
    let (w, h, frame) = (128usize, 96usize, 2u32);
    let mut master = serve_command(
        &token,
        &out,
        &[
            "--frames=0..6",
            "--width=128",
            "--height=96",
            // Long enough that the run is still going when the screenshot is taken (12 s in, then
            // the viewer's start-up, which a busy machine can stretch to several seconds).
            "--deadline=40s",
            "--method=amqs",
            &listen,
        ],
    )
    .stderr(Stdio::null())
    .spawn()
    .unwrap();
    let url = format!("http://127.0.0.1:{port}");
    let mut worker = worker_command(&url, &token, &d.path().join("cache"))
        .spawn()
        .unwrap();
    let started = Instant::now();
    while started.elapsed() < Duration::from_secs(9) {
        std::thread::sleep(Duration::from_millis(100));
    }
    worker.kill().unwrap();
    let _ = worker.wait();
    // Results already sent are ingested, and the run panel's figure (cached for 2 s) is computed
    // again after the last of them.
    std::thread::sleep(Duration::from_secs(3));
    let png = d.path().join("estimate.png");
    viewer_shot(
        &[
            "--master",
            &url,
            "--token-file",
            token.to_str().unwrap(),
            "--frame",
            &frame.to_string(),
            "--view",
            "estimate",
        ],
        &png,
    );
    let estimate = Shot::read(&png);
    // The reference: the same frame at 512 spp with another seed (the run's is 0).
    let reference = d.path().join("ref");
    let st = Command::new(bin("gridlight-worker"))
        .args([
            "render", "--frames", "2..3", "--width", "128", "--height", "96",
        ])
        .args(["--spp", "512", "--seed", "1", "--out"])
        .arg(&reference)
        .stdout(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success(), "the reference render failed");
    let st = master.wait().unwrap();
    assert!(st.success(), "the master failed");
    let m = &estimate.meta;
    assert_eq!(
        (m["view"].as_str(), m["method"].as_str()),
        (Some("estimate"), Some("amqs"))
    );
    assert_eq!(m["has_estimate"], true, "{m}");
    assert_eq!(m["finished"], false, "the run should still be going: {m}");
    assert_eq!(m["image_size"], serde_json::json!([w, h]), "{m}");

    // The store as the run left it: per pixel of the frame, σ̂/√N (0 where it has fewer than two
    // results, as the master sends it), and the pixel's mean luminance.
    let store = gridlight_master::store::Store::open(&out.join("run.store")).unwrap();
    let per_result = store.keys().spp_per_pass;
    let est = store.estimates(per_result);
    let n = w * h;
    let first = frame as usize * n;
    let std_error: Vec<f32> = (first..first + n)
        .map(|i| {
            let v = est.variance[i];
            if v.is_finite() {
                (v / est.count[i] as f32).sqrt()
            } else {
                0.0
            }
        })
        .collect();
    let with_estimate = (first..first + n)
        .filter(|&i| est.variance[i].is_finite())
        .count();
    assert!(
        with_estimate > n * 9 / 10,
        "only {with_estimate} of {n} pixels have an estimate"
    );

    // The estimate view, texel by texel: the colour drawn at each pixel's centre is heat(σ̂/√N / s),
    // s the frame's 99th percentile, as the legend says (measured: every texel exact).
    let mut sorted = std_error.clone();
    sorted.sort_by(f32::total_cmp);
    let scale = sorted[((n - 1) as f64 * 0.99).round() as usize].max(1e-6);
    let shades: std::collections::HashSet<[u8; 3]> =
        std_error.iter().map(|&e| heat(e / scale)).collect();
    assert!(
        shades.len() > 50,
        "the frame's estimates take only {} colours: nothing to compare",
        shades.len()
    );
    let r: Vec<f64> = m["image_rect"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let mut off = 0usize;
    let mut worst = (0i32, 0usize);
    for y in 0..h {
        for x in 0..w {
            let sx = r[0] + (x as f64 + 0.5) * (r[2] - r[0]) / w as f64;
            let sy = r[1] + (y as f64 + 0.5) * (r[3] - r[1]) / h as f64;
            let got = estimate.image.get_pixel(sx as u32, sy as u32).0;
            let want = heat(std_error[y * w + x] / scale);
            let d = (0..3)
                .map(|c| (got[c] as i32 - want[c] as i32).abs())
                .max()
                .unwrap();
            if d > worst.0 {
                worst = (d, y * w + x);
            }
            // Two levels: the viewer's f32 arithmetic and the display's rounding.
            off += (d > 2) as usize;
        }
    }
    eprintln!(
        "estimate view: {off} of {n} texels off the store's σ̂/√N by more than 2 levels (worst {} at pixel {})",
        worst.0, worst.1
    );
    assert_eq!(off, 0, "the estimate view does not draw the store's σ̂/√N");

    // The run panel's figure is the store's: the RMS over pixels with an estimate of σ̂/√N.
    let store_rmse = store.mean_error_sq(per_result).unwrap().sqrt();
    let (now, then) = (
        m["estimated_rmse"].as_f64().unwrap(),
        m["predicted_rmse"].as_f64().unwrap(),
    );
    eprintln!("estimated RMSE: run panel {now:.5}, store {store_rmse:.5}; predicted {then:.5}");
    assert!(
        (now / store_rmse - 1.0).abs() < 1e-3,
        "the run panel says an estimated RMSE of {now}, the store's estimates {store_rmse}"
    );
    // (The predicted figure is the estimate scaled by the samples still to come: shown, not checked.)

    // Calibration: the frame's estimated RMSE against its true error, the RMS over the same pixels of
    // the mean luminance's distance from the reference's.
    let recs = store.records();
    let refl = gridlight_tests::frame(&reference, frame).rgb();
    let (mut est_sq, mut true_sq, mut k) = (0.0f64, 0.0f64, 0usize);
    for p in 0..n {
        let i = first + p;
        if !est.variance[i].is_finite() {
            continue;
        }
        let r = &recs[store.record_of(i as u64) as usize];
        let mean = gridlight_master::estimates::luminance(r.sum) as f64 / r.count as f64;
        let truth = gridlight_master::estimates::luminance(refl[p]) as f64;
        est_sq += (std_error[p] as f64).powi(2);
        true_sq += (mean - truth).powi(2);
        k += 1;
    }
    let (est_rmse, true_rmse) = ((est_sq / k as f64).sqrt(), (true_sq / k as f64).sqrt());
    let factor = est_rmse / true_rmse;
    eprintln!(
        "frame {frame}: estimated RMSE {est_rmse:.5}, true {true_rmse:.5} (estimate/truth {factor:.3}); mean spp {}",
        m["mean_spp"]
    );
    // σ̂/√N is the standard error of independent samples; the run's Owen-Sobol samples are
    // stratified, so its means are better than that and the estimate overstates the error, the more
    // so the more samples a pixel has. Measured on this 2-core machine in three runs: 3.10×, 3.24×
    // and 3.49× the truth at 17.6, 20.6 and 23.0 spp mean (0.0431 vs 0.0139, 0.0391 vs 0.0121,
    // 0.0365 vs 0.0105). With `--sampler independent` it was 0.69× (0.0530 vs 0.0769 at 13.0 spp):
    // there AMQS gives fewer samples to pixels whose first ones missed the rare bright paths. The
    // band [1.5, 6] leaves about a factor 2 below and 1.7 above what was measured, for a machine that
    // reaches other spp in 9 s; at the ~20 spp reached here a missing /N (×4.5) or a σ̂ divided by N
    // twice (÷4.5) falls outside it. The reference's own error (512 spp) is negligible beside the
    // run's.
    assert!(
        (1.5..=6.0).contains(&factor),
        "frame {frame}: estimated RMSE {est_rmse:.5}, true {true_rmse:.5}: {factor:.2}× the truth"
    );
}

#[test]
fn run_with_view_opens_the_viewer_on_its_own_run() {
    let _g = lock();
    let d = tempfile::tempdir().unwrap();
    // GRIDLIGHT_VIEWER stands in a script that records how it was called, then runs the real viewer
    // with a screenshot so it exits on its own.
    let script = d.path().join("viewer.sh");
    let png = d.path().join("view.png");
    std::fs::write(
        &script,
        format!(
            "#!/bin/sh\necho \"$@\" > {args}\nprintf %s \"$GRIDLIGHT_TOKEN\" > {secret}\nexec {viewer} \"$@\" --frame 1 --screenshot {png}\n",
            args = d.path().join("args").display(),
            secret = d.path().join("secret").display(),
            viewer = bin("gridlight-viewer").display(),
            png = png.display()
        ),
    )
    .unwrap();
    Command::new("chmod")
        .arg("+x")
        .arg(&script)
        .status()
        .unwrap();
    let out = d.path().join("out");
    // Every command line on the machine while the run goes (the master's workers and viewer among
    // them), to look for the secret in afterwards.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let watcher = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let mut seen = std::collections::BTreeSet::new();
            while !stop.load(std::sync::atomic::Ordering::SeqCst) {
                for e in std::fs::read_dir("/proc").unwrap().flatten() {
                    if let Ok(c) = std::fs::read(e.path().join("cmdline")) {
                        seen.insert(String::from_utf8_lossy(&c).replace('\0', " "));
                    }
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            seen
        })
    };
    let o = under_x(
        Command::new(bin("gridlight-master"))
            .args([
                "run", "--view", "--frames", "0..3", "--width", "48", "--height", "36",
            ])
            .args(["--deadline", "10s", "--workers", "1", "--out"])
            .arg(&out)
            .env("GRIDLIGHT_VIEWER", &script),
        Duration::from_secs(90),
    );
    stop.store(true, std::sync::atomic::Ordering::SeqCst);
    let command_lines = watcher.join().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // The run's secret, as the viewer received it in its environment.
    let secret = std::fs::read_to_string(d.path().join("secret")).unwrap();
    assert!(
        secret.len() >= 16,
        "the token did not reach the viewer (got {} characters)",
        secret.len()
    );
    let viewer_line = command_lines
        .iter()
        .any(|l| l.contains("gridlight-viewer") && l.contains("--master"));
    let worker_line = command_lines
        .iter()
        .any(|l| l.contains("gridlight-worker") && l.contains("connect"));
    assert!(
        viewer_line && worker_line,
        "the watch saw the viewer ({viewer_line}) and a worker ({worker_line})"
    );
    for l in &command_lines {
        assert!(!l.contains(&secret), "the token is on a command line: {l}");
    }
    let mut logs = vec![
        String::from_utf8_lossy(&o.stdout).to_string(),
        String::from_utf8_lossy(&o.stderr).to_string(),
    ];
    for e in std::fs::read_dir(out.join("logs")).unwrap().flatten() {
        logs.push(std::fs::read_to_string(e.path()).unwrap());
    }
    assert!(
        logs.iter().any(|l| l.contains("registered as worker")),
        "a worker's log was read: {logs:?}"
    );
    for log in &logs {
        for line in log.lines() {
            assert!(
                !line.contains(&secret),
                "the token is in a log line: {line}"
            );
        }
    }
    let args = std::fs::read_to_string(d.path().join("args")).unwrap();
    assert!(args.starts_with("--master http://127.0.0.1:"), "{args}");
    assert!(
        args.contains(&format!("--outputs {}", out.display())),
        "{args}"
    );
    assert!(
        !args.contains(&secret),
        "the token is in the viewer's arguments: {args}"
    );
    // xvfb-run returns when the master does; the viewer may still be writing.
    let t = Instant::now();
    while !png.exists() && t.elapsed() < Duration::from_secs(30) {
        std::thread::sleep(Duration::from_millis(100));
    }
    let s = Shot::read(&png);
    assert_eq!(s.meta["frame"], 1);
    assert!(distinct_colours(&s.image) > 300);
}
