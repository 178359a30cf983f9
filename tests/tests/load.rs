//! Load: 256 synthetic workers (light, in one process, each on its own connection) against a real
//! master for a bounded time — every one registers, no RPC fails before the run is over, the master's
//! resident memory stays flat, and the ingest rate is printed (a figure, not a pass mark: speed
//! goals live in `gridlight-master bench grid`).

use gridlight_tests::bench_grid;

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[s.len() / 2]
}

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
    // Memory: after the first quarter it stays flat. Compare the medians of the two halves of the
    // window from T/4 to 1 s before results stop (samples are 250 ms apart; the sampler starts with
    // the master process, before its store exists; samples swing with the requests in flight,
    // 256 × up to 0.8 MB). Flat is judged on the master's own (anonymous) memory, where a leak would
    // show: the rest of its RSS is the store's file pages, which every flush gives back and the next
    // pass faults in again as the kernel sees fit — bounded by the store's size (74 MB here), and
    // seen to rise by 10 MB between the halves with the anonymous part flat. All of it must stay
    // within the 256 MB.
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
    let accepting = (r["accepting_s"].as_f64().unwrap() * 4.0) as usize;
    let window = rss.len() / 4..accepting.saturating_sub(4).min(rss.len());
    assert!(window.len() >= 40, "only {} RSS samples", window.len());
    let halves = |v: &[f64]| {
        let w = &v[window.clone()];
        let (a, b) = w.split_at(w.len() / 2);
        (median(a), median(b))
    };
    let (ma, mb) = halves(&rss);
    let (aa, ab) = halves(&anon);
    eprintln!("RSS median {ma:.1} MB then {mb:.1} MB (anonymous {aa:.1} then {ab:.1} MB)");
    assert!(
        ab - aa < 0.04 * aa,
        "the master's own memory grows: median {aa:.1} MB then {ab:.1} MB: {anon:?}"
    );
    let store_mb = 320.0 * 240.0 * 48.0 * 20.0 / (1u64 << 20) as f64;
    assert!(
        rss.iter().zip(&anon).all(|(r, a)| r - a <= store_mb + 32.0),
        "file pages beyond the store's {store_mb:.0} MB and the binary's"
    );
    assert!(
        ma.max(mb) <= 256.0,
        "the master's RSS medians {ma:.1} / {mb:.1} MB exceed 256 MB: {rss:?}"
    );
    assert!(
        r["overshoot_s"].as_f64().unwrap() <= 0.01 * seconds,
        "outputs after the deadline"
    );
}
