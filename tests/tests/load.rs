//! Load: 256 synthetic workers (light, in one process, each on its own connection) against a real
//! master for a bounded time — every one registers, no RPC fails before the run is over, the master's
//! resident memory stays flat, and the ingest rate is printed (a figure, not a pass mark: speed
//! goals live in `gridlight-master bench grid`).

use gridlight_tests::bench_grid;

#[test]
fn two_hundred_fifty_six_workers_keep_the_master_flat_and_error_free() {
    let seconds = 30.0;
    let r = bench_grid(&["--workers", "256", "--seconds", &seconds.to_string()]);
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
    // Memory, flat by design: what a result costs the master while it is live is bounded — at most
    // RESULT_PERMITS requests read and decoded at once (the admission gate; each as its raw body
    // and its decoded vectors), the ingestion queue's bytes, and one HTTP/2 connection window of
    // raw bytes per worker for the rest, which wait unread in flow control — and glibc gives a
    // freed result's memory straight back (master-cli's mmap threshold). So the master's own
    // (anonymous) memory stays below its start-up state plus that bound, however far the store
    // falls behind (on a busy machine the queue fills and requests wait seconds at the gate).
    // Measured: 106–138 MB at most in three runs on a machine busy with builds (before the gate and
    // the mmap threshold 160–250 MB, still rising at the end of the run).
    let series = |key: &str| -> Vec<f64> {
        r[key]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect()
    };
    let (rss, anon) = (series("rss_mb"), series("rss_anon_mb"));
    assert_eq!(rss.len(), anon.len());
    assert!(anon.len() >= 40, "only {} RSS samples", anon.len());
    use gridlight_master::control::gate;
    let mb = |b: f64| b / (1u64 << 20) as f64;
    // The synthetic workers' results (bench grid's 65536-pixel jobs): f32 RGB sums and counts, under
    // 1 MB with the protobuf framing; counted twice (body and decoded), with 2× for the allocator's pages.
    let result_mb = 1.0;
    let live_mb = gate::RESULT_PERMITS as f64 * 2.0 * 2.0 * result_mb
        + mb(gridlight_master::store::INGEST_QUEUED_BYTES as f64)
        + 256.0 * mb(gate::CONNECTION_WINDOW as f64);
    // The master's own state besides results (runtime, scheduler, 256 connections' buffers, the
    // frame reader): not measured apart from them; allowed 80 MB.
    let own_mb = 80.0;
    let max_anon = anon.iter().cloned().fold(0.0, f64::max);
    eprintln!(
        "anonymous memory at most {max_anon:.1} MB (bound {:.0} MB: {own_mb:.0} own + {live_mb:.0} live); RSS at most {:.1} MB",
        own_mb + live_mb,
        rss.iter().cloned().fold(0.0, f64::max)
    );
    assert!(
        max_anon <= own_mb + live_mb,
        "the master's own memory reached {max_anon:.1} MB, above its bound of {:.0} MB: {anon:?}",
        own_mb + live_mb
    );
    // The rest of its RSS is the store's file pages (74 MB here, which every flush gives back and
    // the next pass faults in again) and the binary's.
    let store_mb = 320.0 * 240.0 * 48.0 * 20.0 / (1u64 << 20) as f64;
    assert!(
        rss.iter().zip(&anon).all(|(r, a)| r - a <= store_mb + 32.0),
        "file pages beyond the store's {store_mb:.0} MB and the binary's"
    );
    assert!(
        r["overshoot_s"].as_f64().unwrap() <= 0.01 * seconds,
        "outputs after the deadline"
    );
}
