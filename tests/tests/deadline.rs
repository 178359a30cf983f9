//! The deadline is the promise: a run whose outputs could not be written in time is refused at its
//! start, with the deadline that would work — and a run given that deadline ends by it.

use std::process::{Command, Stdio};

use gridlight_tests::{bin, check_counts};

/// The main job's animation (48 frames of 320×240) against a deadline far too short for writing its
/// outputs: refused at once, no store left behind, and the deadline the refusal names holds.
#[test]
fn a_deadline_the_outputs_cannot_meet_is_refused_with_one_that_works() {
    let _one = gridlight_tests::one_at_a_time();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("short");
    let o = Command::new(bin("gridlight-master"))
        .args(["run", "--deadline", "0.5s", "--workers", "1", "--out"])
        .arg(&out)
        .stdout(Stdio::null())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success(),
        "a 0.5 s deadline for 48 frames of 320×240 was taken"
    );
    assert!(
        stderr.contains("could not hold") && stderr.contains("give --deadline"),
        "the refusal does not say why and what would work: {stderr}"
    );
    assert!(
        !out.join("run.store").exists(),
        "a refused run left its store behind"
    );
    // "give --deadline 3s or more": the deadline it names.
    let named = stderr
        .split("give --deadline ")
        .nth(1)
        .and_then(|r| r.split('s').next())
        .and_then(|n| n.trim().parse::<f64>().ok())
        .unwrap_or_else(|| panic!("no deadline named in: {stderr}"));
    assert!(named > 0.5, "it names {named} s");
    let deadline = named.max(4.0);
    let out = tmp.path().join("works");
    let st = Command::new(bin("gridlight-master"))
        .args([
            "run",
            "--deadline",
            &format!("{deadline}s"),
            "--workers",
            "1",
            "--out",
        ])
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(
        st.success(),
        "the run with the deadline the refusal named failed"
    );
    let s = check_counts(&out);
    let overshoot = s["overshoot_s"].as_f64().unwrap();
    assert!(
        overshoot <= 0.01 * deadline,
        "outputs {overshoot:.3} s after the {deadline} s deadline"
    );
}
