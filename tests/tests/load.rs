//! Load: 256 synthetic workers (light, in one process, each on its own connection) against a real
//! master for a bounded time — every one registers, no RPC fails before the run is over, the master's
//! resident memory stays flat, and the ingest rate is printed (a figure, not a pass mark: speed
//! goals live in `gridlight-master bench grid`). Also: GPU-rate workers get deep jobs end to end.

use std::process::Command;

use gridlight_tests::bin;

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[s.len() / 2]
}

/// The tests here sample one master's memory and load the machine: one at a time.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn two_hundred_fifty_six_workers_keep_the_master_flat_and_error_free() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let seconds = 30.0;
    let out = Command::new(bin("gridlight-master"))
        .args([
            "bench",
            "grid",
            "--workers",
            "256",
            "--seconds",
            &seconds.to_string(),
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "bench grid failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let line = String::from_utf8_lossy(&out.stdout);
    let r: serde_json::Value = serde_json::from_str(line.trim()).expect("one JSON line");
    eprintln!(
        "256 workers: {:.1} M pixel results/s ingested, master at {:.2} cores, RSS {:.0} MB at T/4, {:.0} MB max, {:.0} MB at the end",
        r["px_per_s"].as_f64().unwrap() / 1e6,
        r["master_cores_used"].as_f64().unwrap(),
        r["rss_mb_at_quarter"].as_f64().unwrap(),
        r["rss_mb_max"].as_f64().unwrap(),
        r["rss_mb_end"].as_f64().unwrap(),
    );
    assert_eq!(r["workers_registered"], 256);
    assert_eq!(r["errors"], 0, "first error: {}", r["first_error"]);
    assert_eq!(
        r["pixel_results_accepted"], r["pixel_results_sent"],
        "every result sent before the end was taken"
    );
    assert!(r["pixel_results_accepted"].as_u64().unwrap() > 0);
    // Memory: after the first quarter (the store's pages are all touched by then) it stays flat.
    // Samples swing with the requests in flight (256 × up to 0.8 MB), so compare the medians of the
    // two halves of the window from T/4 to 1 s before results stop (samples are 250 ms apart; the
    // sampler starts with the master process, before its store exists).
    let rss: Vec<f64> = r["rss_mb"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    let accepting = (r["accepting_s"].as_f64().unwrap() * 4.0) as usize;
    let window = &rss[rss.len() / 4..accepting.saturating_sub(4).min(rss.len())];
    assert!(window.len() >= 40, "only {} RSS samples", window.len());
    let (a, b) = window.split_at(window.len() / 2);
    let (ma, mb) = (median(a), median(b));
    eprintln!("RSS median {ma:.1} MB then {mb:.1} MB");
    assert!(
        mb - ma < 0.04 * ma,
        "resident memory grows: median {ma:.1} MB then {mb:.1} MB: {rss:?}"
    );
    assert!(
        r["overshoot_s"].as_f64().unwrap() <= 0.01 * seconds,
        "outputs after the deadline"
    );
}

/// Workers that render 100 M samples/s (and say so) get jobs of many passes per pixel over real gRPC:
/// the master takes far more samples than pixel results, at under a byte a sample each way, and the
/// outputs are still done by the deadline.
#[test]
fn gpu_rate_workers_get_deep_jobs_over_the_wire() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let seconds = 6.0;
    let out = Command::new(bin("gridlight-master"))
        .args([
            "bench",
            "grid",
            "--workers",
            "4",
            "--seconds",
            &seconds.to_string(),
        ])
        .args(["--worker-rate", "100e6"])
        // Small enough that the time left always holds many sweeps: depth is set by the rates.
        .args(["--width", "160", "--height", "120", "--frames", "24"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "bench grid failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).expect("one JSON line");
    eprintln!(
        "4 workers at 100 M samples/s: {:.0} M samples/s accepted, {:.1} a result, wire {}",
        r["samples_per_s"].as_f64().unwrap() / 1e6,
        r["samples_per_result"].as_f64().unwrap(),
        r["wire_bytes_per_sample"]
    );
    assert_eq!(r["errors"], 0, "first error: {}", r["first_error"]);
    assert_eq!(r["worker_rate"], 100e6);
    let per_result = r["samples_per_result"].as_f64().unwrap();
    assert!(
        per_result >= 12.0,
        "results of {per_result} samples: jobs did not deepen"
    );
    for way in ["to_master", "to_workers"] {
        let b = r["wire_bytes_per_sample"][way].as_f64().unwrap();
        assert!(b < 1.0, "{b} bytes a sample {way}");
    }
    let accepted = r["samples_accepted"].as_f64().unwrap();
    let pixels = r["pixel_results_accepted"].as_f64().unwrap();
    assert!(
        (accepted / pixels - per_result).abs() < 1e-6 && pixels > 0.0,
        "samples_per_result is samples over pixel results"
    );
    assert!(
        r["overshoot_s"].as_f64().unwrap() <= 0.01 * seconds,
        "outputs after the deadline: {}",
        r["overshoot_s"]
    );
}
