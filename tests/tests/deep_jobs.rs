//! Deep jobs end to end: synthetic workers at a GPU's rate against a real master over loopback gRPC.
//! Its own test binary: run beside the 256-worker load test it disturbed that test's memory samples.

use gridlight_tests::bench_grid;

/// Workers that render 100 M samples/s (and say so) get jobs of many passes per pixel over real gRPC:
/// the master takes far more samples than pixel results, at under a byte a sample each way, and the
/// outputs are still done by the deadline.
#[test]
fn gpu_rate_workers_get_deep_jobs_over_the_wire() {
    let seconds = 6.0;
    let r = bench_grid(&[
        "--workers",
        "4",
        "--seconds",
        &seconds.to_string(),
        "--worker-rate",
        "100e6",
        // Small enough that the time left always holds many sweeps: depth is set by the rates.
        "--width",
        "160",
        "--height",
        "120",
        "--frames",
        "24",
    ]);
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
