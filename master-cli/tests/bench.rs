//! The `gridlight-master bench` commands keep their output contracts.

use gridlight_master::store::Layout;

/// `bench store` keeps its JSON contract (today's keys plus `seconds`) for both layouts, and its
/// read-back of every frame finds every sample it fed.
#[test]
fn bench_store_prints_its_figures() {
    for layout in [Layout::WALK, Layout::FRAME_MAJOR] {
        let dir = tempfile::tempdir().unwrap();
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_gridlight-master"))
            .args([
                "bench", "store", "--width", "64", "--height", "48", "--frames", "12",
            ])
            .args(["--seconds", "0.5", "--job-pixels", "1000", "--read-frames"])
            .args(["--layout", layout, "--dir"])
            .arg(dir.path())
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let r: serde_json::Value =
            serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).unwrap();
        for key in [
            "px_per_s",
            "rss_mb",
            "pixel_results",
            "store_bytes",
            "seconds",
            "frames_read_s",
        ] {
            assert!(r[key].as_f64().is_some(), "{layout}: {key} in {r}");
        }
        assert_eq!(r["layout"], layout);
        assert!(r["pixel_results"].as_u64().unwrap() > 0);
        assert!(r["seconds"].as_f64().unwrap() >= 0.5);
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            0,
            "the benchmark's store is removed"
        );
    }
}
