//! End-to-end tests that cross process boundaries (master, workers, viewer) and checks of the workspace's
//! shape, such as which crate may depend on which. The tests live in `tests/tests/`; this library only
//! holds helpers they share.

use std::path::PathBuf;

/// The workspace root (the folder holding the root `Cargo.toml`).
pub fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ lives inside the workspace")
        .to_path_buf()
}

use std::collections::HashMap;
use std::path::Path;

/// Holds the tests of one test file that start processes one at a time: side by side they would fight
/// for the machine's cores and miss their deadlines. A test that failed holding it does not poison it.
pub fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// A built workspace binary (`cargo test --workspace` builds them all beside the test executables).
pub fn bin(name: &str) -> PathBuf {
    // target/<profile>/deps/<test>-… → target/<profile>/<name>
    let exe = std::env::current_exe().expect("the test executable");
    let p = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile>/deps")
        .join(name);
    assert!(
        p.exists(),
        "{} not built (cargo test --workspace builds it)",
        p.display()
    );
    p
}

/// An EXR's channels by name, as f32 (read through the frame-file contract, [`gridlight_frames`]).
#[derive(Debug)]
pub struct Exr {
    pub channels: HashMap<String, Vec<f32>>,
}

impl Exr {
    /// Interleaved R, G, B.
    pub fn rgb(&self) -> Vec<[f32; 3]> {
        let (r, g, b) = (
            &self.channels["R"],
            &self.channels["G"],
            &self.channels["B"],
        );
        (0..r.len()).map(|i| [r[i], g[i], b[i]]).collect()
    }
}

pub fn read_exr(path: &Path) -> Exr {
    let e = gridlight_frames::read_exr(path).unwrap_or_else(|e| panic!("{e}"));
    Exr {
        channels: e.channels.into_iter().collect(),
    }
}

/// Absolute frame `f` of the outputs in `dir`.
pub fn frame(dir: &Path, f: u32) -> Exr {
    read_exr(&gridlight_frames::frame_path(dir, f, "exr"))
}

pub fn summary(dir: &Path) -> serde_json::Value {
    let p = dir.join("summary.json");
    serde_json::from_slice(&std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display())))
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// The accounting every run must keep: no pixel holds more samples than the passes handed out allow,
/// the spp sum equals `samples_accepted`, and every frame is written (EXR with its channels, PNG).
/// Returns the summary.
pub fn check_counts(dir: &Path) -> serde_json::Value {
    let s = summary(dir);
    let passes = s["passes"].as_u64().expect("passes");
    let per_pass = s["spp_per_pass"].as_u64().expect("spp_per_pass");
    let first = s["first_frame"].as_u64().expect("first_frame") as u32;
    let frames = s["frames"].as_u64().expect("frames") as u32;
    let pixels = (s["width"].as_u64().unwrap() * s["height"].as_u64().unwrap()) as usize;
    let mut total = 0u64;
    for f in first..first + frames {
        let e = frame(dir, f);
        for c in ["R", "G", "B", "spp", "reconstructed"] {
            assert_eq!(
                e.channels.get(c).map(Vec::len),
                Some(pixels),
                "frame {f}: channel {c}"
            );
        }
        for c in ["R", "G", "B"] {
            assert!(
                e.channels[c].iter().all(|v| v.is_finite() && *v >= 0.0),
                "frame {f}: a non-finite or negative {c}"
            );
        }
        for &spp in &e.channels["spp"] {
            assert!(
                spp as u64 <= passes * per_pass,
                "frame {f}: a pixel has {spp} spp after {passes} passes"
            );
            total += spp as u64;
        }
        assert!(dir.join(format!("frame_{f:04}.png")).exists());
    }
    assert_eq!(
        total,
        s["samples_accepted"].as_u64().unwrap(),
        "spp sum vs samples_accepted"
    );
    s
}

/// A TCP port free on 127.0.0.1 just now (for a child process to listen on).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port on 127.0.0.1")
        .port()
}

/// `gridlight-worker connect` to `url` with the token file and a scene cache, output discarded; callers
/// add what differs (a name, `--tls-ca`, a log for stderr) and spawn it.
pub fn worker_command(url: &str, token: &Path, cache: &Path) -> std::process::Command {
    let mut c = std::process::Command::new(bin("gridlight-worker"));
    c.args(["connect", "--master", url, "--token-file"])
        .arg(token)
        .arg("--cache")
        .arg(cache)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null());
    c
}

/// Runs `gridlight-master bench grid` with `args` and returns its JSON line (panics, with its stderr,
/// when it fails).
pub fn bench_grid(args: &[&str]) -> serde_json::Value {
    let out = std::process::Command::new(bin("gridlight-master"))
        .args(["bench", "grid"])
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "bench grid failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).expect("one JSON line")
}
