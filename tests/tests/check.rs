//! `gridlight-master check DIR` on a finished run and on copies of its outputs damaged one way each:
//! a frame file missing, one pixel's spp changed, a NaN in a colour channel. The untouched run passes;
//! each damaged copy is a non-zero exit whose message names the problem — the frame, and `spp` or
//! `NaN` — and a JSON line with `ok: false` and that problem listed.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;

use gridlight_tests::{bin, check_counts};

const FRAMES: u32 = 4;
const PIXELS: usize = 32 * 24;

/// One short finished run (builtin Cornell box, 4 frames of 32×24, MQS, 8 s, one local worker), made
/// once for every test here, in the target's scratch folder. A failure to make it fails every test
/// with the same message (not only the first to ask, with the others trying again).
fn finished_run() -> &'static Path {
    static RUN: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    match RUN.get_or_init(make_run) {
        Ok(p) => p,
        Err(e) => panic!("{e}"),
    }
}

fn make_run() -> Result<PathBuf, String> {
    let _one = gridlight_tests::one_at_a_time();
    let scratch = Path::new(env!("CARGO_TARGET_TMPDIR"));
    // The worker compiles its pipelines inside the deadline; with a cold shader cache (a shader just
    // changed) that can take longer than the whole run on a busy machine. One tiny render fills it.
    let warm = Command::new(bin("gridlight-worker"))
        .args([
            "render",
            "--scene",
            "builtin:cornell",
            "--frames",
            "0..1",
            "--width",
            "8",
            "--height",
            "8",
            "--spp",
            "1",
            "--out",
        ])
        .arg(scratch.join("check-warm"))
        .output()
        .unwrap();
    if !warm.status.success() {
        return Err(format!(
            "the warm-up render failed: {}",
            String::from_utf8_lossy(&warm.stderr)
        ));
    }
    let out = scratch.join("check-run");
    let _ = std::fs::remove_dir_all(&out);
    let o = Command::new(bin("gridlight-master"))
        .args([
            "run",
            "--scene",
            "builtin:cornell",
            "--frames",
            &format!("0..{FRAMES}"),
            "--width",
            "32",
            "--height",
            "24",
            "--method",
            "mqs",
            "--deadline",
            "8s",
            "--workers",
            "1",
            "--out",
        ])
        .arg(&out)
        .stdout(Stdio::null())
        .output()
        .unwrap();
    if !o.status.success() {
        return Err(format!(
            "the run to check failed: {}",
            String::from_utf8_lossy(&o.stderr)
        ));
    }
    // The harness's own recount agrees before `check` is asked anything.
    let s = std::panic::catch_unwind(|| check_counts(&out))
        .map_err(|_| "the run's outputs fail the harness's own recount (see above)".to_string())?;
    if s["samples_accepted"].as_u64().unwrap_or(0) == 0 {
        return Err(format!(
            "a run with no samples checks nothing: {s}\nworker log: {}",
            std::fs::read_to_string(out.join("logs/worker-0.log")).unwrap_or_default()
        ));
    }
    Ok(out)
}

/// A copy of the run's files (flat: frames, summary, store) in a fresh folder.
fn copy_of_run() -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(finished_run()).unwrap() {
        let p = e.unwrap().path();
        if p.is_file() {
            std::fs::copy(&p, d.path().join(p.file_name().unwrap())).unwrap();
        }
    }
    d
}

struct Checked {
    ok: bool,
    json: serde_json::Value,
    stderr: String,
}

fn check(dir: &Path) -> Checked {
    let o = Command::new(bin("gridlight-master"))
        .arg("check")
        .arg(dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    let json = serde_json::from_str(stdout.lines().last().unwrap_or_default())
        .unwrap_or_else(|e| panic!("check printed no JSON line ({e}): {stdout:?}"));
    Checked {
        ok: o.status.success(),
        json,
        stderr: String::from_utf8_lossy(&o.stderr).into_owned(),
    }
}

/// `check` fails on `dir`, and both its error and its JSON's `problems` name every one of `words`.
fn fails_naming(dir: &Path, words: &[&str]) {
    let c = check(dir);
    assert!(
        !c.ok,
        "check passed damaged outputs: {}\n{}",
        c.json, c.stderr
    );
    assert_eq!(c.json["ok"], false, "{}", c.json);
    let problems = c.json["problems"].to_string();
    for w in words {
        assert!(
            c.stderr.contains(w),
            "the error does not name {w:?}: {}",
            c.stderr
        );
        assert!(
            problems.contains(w),
            "the problems do not name {w:?}: {problems}"
        );
    }
}

/// Rewrites absolute frame `f`'s EXR with `edit` applied to its channels (by name).
fn edit_frame(dir: &Path, f: u32, edit: impl FnOnce(&mut [(String, Vec<f32>)])) {
    let path = gridlight_frames::frame_path(dir, f, "exr");
    let mut e = gridlight_frames::read_exr(&path).unwrap();
    edit(&mut e.channels);
    gridlight_frames::write_exr(
        &path,
        (e.width, e.height),
        e.channels
            .iter()
            .map(|(n, v)| (n.as_str(), v.clone()))
            .collect(),
        gridlight_frames::Compression::None,
    )
    .unwrap();
}

fn channel<'a>(channels: &'a mut [(String, Vec<f32>)], name: &str) -> &'a mut Vec<f32> {
    &mut channels
        .iter_mut()
        .find(|(n, _)| n == name)
        .unwrap_or_else(|| panic!("no {name} channel"))
        .1
}

#[test]
fn a_finished_run_passes_the_check() {
    let c = check(finished_run());
    assert!(
        c.ok,
        "check failed an untouched run: {}\n{}",
        c.json, c.stderr
    );
    assert_eq!(c.json["ok"], true, "{}", c.json);
    assert_eq!(c.json["problems"], serde_json::json!([]), "{}", c.json);
    assert_eq!(c.json["frames"], FRAMES, "{}", c.json);
    assert_eq!(c.json["spp_sum"], c.json["samples_accepted"], "{}", c.json);
    // A copy is the same run (what the damaged cases start from).
    let d = copy_of_run();
    assert!(check(d.path()).ok);
}

#[test]
fn a_missing_frame_fails_the_check_naming_the_frame() {
    let d = copy_of_run();
    std::fs::remove_file(gridlight_frames::frame_path(d.path(), 1, "exr")).unwrap();
    fails_naming(d.path(), &["frame 1:", "frame_0001.exr", "missing"]);
}

#[test]
fn one_pixel_with_another_spp_fails_the_check_naming_the_frame_and_spp() {
    let d = copy_of_run();
    edit_frame(d.path(), 2, |ch| {
        let spp = channel(ch, "spp");
        assert_eq!(spp.len(), PIXELS);
        // One sample more on one pixel: neither the frame's sum nor the run's holds any longer.
        spp[PIXELS / 2] += 1.0;
    });
    fails_naming(d.path(), &["frame 2:", "spp", "samples_accepted"]);
}

#[test]
fn a_nan_in_a_colour_channel_fails_the_check_naming_the_frame_the_pixel_and_nan() {
    let d = copy_of_run();
    edit_frame(d.path(), 3, |ch| {
        // Pixel (5, 2) of a 32-wide frame.
        channel(ch, "G")[2 * 32 + 5] = f32::NAN;
    });
    fails_naming(d.path(), &["frame 3:", "(5, 2)", "G = NaN"]);
}
