//! Workers under a real cluster scheduler: `scripts/slurm_grid.sh` installs Slurm and MUNGE, starts
//! them on a private one-node configuration, serves an 80 s run and submits its workers as a job
//! array; mid-run one task is cancelled and one requeued. The run must still end by its deadline with
//! its outputs complete and its accounting intact — recounted here from the EXRs as well —, the
//! cancelled task's job must be counted lost, and the requeued task must run again and register
//! again (its own report of its second run says so). OUT lies inside a private (0700) folder, as a
//! `mktemp -d` or root's home would be: munged, which runs as user munge, must not need to enter it.

use std::os::unix::fs::PermissionsExt;
use std::path::Path;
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
    // A private folder above OUT, one level up: only root may enter it.
    std::fs::set_permissions(tmp.path(), std::fs::Permissions::from_mode(0o700)).unwrap();
    assert_eq!(
        std::fs::metadata(tmp.path()).unwrap().permissions().mode() & 0o7777,
        0o700
    );
    let out = tmp.path().join("private/grid");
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
    eprintln!("slurm_grid.sh: {last}");
    assert!(
        o.status.success(),
        "slurm_grid.sh failed: {r}\nstderr:\n{stderr}"
    );
    assert_eq!(r["ok"], true, "{r}");
    assert_eq!(r["workers_submitted"], 4, "{r}");
    // Both preemptions took effect: the cancelled task stopped, the requeued one ran again.
    assert_eq!(r["workers_preempted"], 2, "{r}");
    assert!(r["overshoot_s"].as_f64().unwrap() <= 1.0, "{r}");
    // The scancel hit a worker holding a job: the master counted its samples lost, before the
    // requeue and before the deadline (which loses the jobs still out as well, preempted or not).
    assert!(r["samples_lost_after_scancel"].as_u64().unwrap() > 0, "{r}");
    assert!(
        r["samples_lost"].as_u64().unwrap() >= r["samples_lost_after_scancel"].as_u64().unwrap(),
        "{r}"
    );
    // The requeued task ran again and registered as a new worker, by its own report of that run
    // (worker-T-1.json: SLURM_RESTART_COUNT is 1), and was there when the master said the run is over.
    let (cancelled, requeued) = (
        r["cancelled_task"].as_str().expect("a task was cancelled"),
        r["requeued_task"].as_str().expect("a task was requeued"),
    );
    assert_ne!(cancelled, requeued, "{r}");
    assert!(
        r["requeued_task_registrations"].as_u64().unwrap() >= 1,
        "{r}"
    );
    assert_eq!(r["requeued_task_finished"], true, "{r}");
    let task = requeued.rsplit('_').next().unwrap();
    let report = |restart: u32| {
        let p = out.join(format!("logs/worker-{task}-{restart}.json"));
        gridlight_frames::WorkerReport::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
    };
    let (before, after) = (report(0), report(1));
    assert!(!before.registrations.is_empty(), "{before:?}");
    assert!(
        !after.registrations.is_empty(),
        "the requeued run never registered: {after:?}"
    );
    assert!(
        after
            .registrations
            .iter()
            .all(|id| !before.registrations.contains(id)),
        "the requeued run registered under the first run's worker id: {before:?} then {after:?}"
    );
    // The master counted every registration the workers report, the requeued run's among them.
    let reported: usize = std::fs::read_dir(out.join("logs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .map(|p| {
            gridlight_frames::WorkerReport::read(&p)
                .unwrap()
                .registrations
                .len()
        })
        .sum();
    assert_eq!(r["workers_seen"].as_u64(), Some(reported as u64), "{r}");
    // munged's files were outside the private folder (user munge could not have entered it), and
    // are gone with it.
    let munge = Path::new(r["munge_dir"].as_str().expect("munge_dir"));
    assert!(!munge.starts_with(tmp.path()), "{r}");
    assert!(!munge.exists(), "{} outlived the script", munge.display());
    // Recounted from the frames by the test harness too (not only by `gridlight-master check`).
    let s = check_counts(&out.join("run"));
    assert_eq!(
        s["samples_accepted"].as_u64(),
        r["samples_accepted"].as_u64(),
        "{r}"
    );
    assert_eq!(s["method"], "mqs");
    // Every daemon the script started is gone (slurmd and slurmctld name OUT, munged its folder).
    let conf = out.join("slurm/slurm.conf");
    for dir in [out.as_path(), munge] {
        let left = Command::new("pgrep")
            .args(["-a", "-f", &format!("{}", dir.display())])
            .output()
            .unwrap();
        assert!(
            String::from_utf8_lossy(&left.stdout).trim().is_empty(),
            "processes of the grid outlived the script ({}): {}",
            conf.display(),
            String::from_utf8_lossy(&left.stdout)
        );
    }
}
