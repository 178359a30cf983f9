//! Workers under a real cluster scheduler: `scripts/slurm_grid.sh` installs Slurm and MUNGE, starts
//! them on a private one-node configuration, serves a 60 s run and submits its workers as a job
//! array; mid-run one task is cancelled and one requeued. The run must still end by its deadline with
//! its outputs complete and its accounting intact — recounted here from the EXRs as well.

use std::process::Command;

use gridlight_tests::{bin, check_counts};

#[test]
fn a_slurm_job_array_of_workers_survives_preemption() {
    let _one = gridlight_tests::one_at_a_time();
    let root = Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0");
    let apt = std::path::Path::new("/usr/bin/apt-get").exists();
    if !root || !apt {
        // CI runs as root on Debian and must run this; elsewhere say so loudly rather than pass.
        let why =
            "the Slurm grid installs slurm-wlm and munge with apt-get and runs slurmd as root";
        if std::env::var("CI").is_ok_and(|v| v == "true") {
            panic!("{why}: under CI=true this test must run (root: {root}, apt-get: {apt})");
        }
        eprintln!("DID NOT RUN: {why} (root: {root}, apt-get: {apt})");
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("grid");
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/slurm_grid.sh");
    let bins = bin("gridlight-master").parent().unwrap().to_path_buf();
    bin("gridlight-worker");
    let o = Command::new("bash")
        .arg(&script)
        .arg(&out)
        .env("GRIDLIGHT_BIN", &bins)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    let stderr = String::from_utf8_lossy(&o.stderr);
    let last = stdout.lines().last().unwrap_or_default();
    let r: serde_json::Value = serde_json::from_str(last)
        .unwrap_or_else(|e| panic!("last line is not JSON ({e}): {last:?}\nstderr:\n{stderr}"));
    assert!(
        o.status.success(),
        "slurm_grid.sh failed: {r}\nstderr:\n{stderr}"
    );
    assert_eq!(r["ok"], true, "{r}");
    assert_eq!(r["workers_submitted"], 4, "{r}");
    assert_eq!(r["workers_preempted"], 2, "{r}");
    // The two first tasks, and those that started on the CPUs the preemptions freed.
    assert!(r["workers_seen"].as_u64().unwrap() >= 3, "{r}");
    assert!(r["overshoot_s"].as_f64().unwrap() <= 1.0, "{r}");
    // Recounted from the frames by the test harness too (not only by `gridlight-master check`).
    let s = check_counts(&out.join("run"));
    assert_eq!(
        s["samples_accepted"].as_u64(),
        r["samples_accepted"].as_u64(),
        "{r}"
    );
    assert_eq!(s["method"], "mqs");
    // Every daemon the script started is gone.
    let conf = out.join("slurm/slurm.conf");
    let left = Command::new("pgrep")
        .args(["-f", &format!("{}", out.display())])
        .output()
        .unwrap();
    assert!(
        String::from_utf8_lossy(&left.stdout).trim().is_empty(),
        "processes of the grid outlived the script ({}): {}",
        conf.display(),
        String::from_utf8_lossy(&left.stdout)
    );
}
