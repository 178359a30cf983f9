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
/// `gridlight-master serve ARGS --token-file TOKEN --out OUT` (ARGS: the run's flags and `--listen`,
/// or `--resume`), stdout discarded; stderr is left to the caller (`output()` captures it, a spawned
/// master should be given a log or `Stdio::null()`).
pub fn serve_command(token: &Path, out: &Path, args: &[&str]) -> std::process::Command {
    let mut c = std::process::Command::new(bin("gridlight-master"));
    c.arg("serve")
        .args(args)
        .arg("--token-file")
        .arg(token)
        .arg("--out")
        .arg(out)
        .env_remove("RUST_BACKTRACE")
        .stdout(std::process::Stdio::null());
    c
}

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

/// A finished run's accounting from its work ledger (`run.ledger`, [`gridlight_master::ledger`]) and its
/// EXRs, per pixel (frame-major): what new work handed out (`handed`), what was still outstanding when
/// the run ended (`outstanding`: lost or rejected and not handed out again, or in flight), and the spp
/// the EXRs hold. Panics, naming the pixel, when a pixel's new work is not one unbroken run of sample
/// indices from 0, or when it holds more than was handed out less what is outstanding (counted twice).
#[derive(Debug)]
pub struct LedgerAccounting {
    pub handed: Vec<u64>,
    pub outstanding: Vec<u64>,
    pub spp: Vec<u64>,
    /// Jobs that handed lost or rejected work out again.
    pub reissued: u64,
    pub records: u64,
    /// The most samples one job held.
    pub largest_job: u64,
}

impl LedgerAccounting {
    /// Samples handed out that are neither outstanding nor in the records (what a killed master was
    /// writing when it died; 0 for a run that was not killed).
    pub fn short(&self) -> u64 {
        (0..self.spp.len())
            .map(|p| self.handed[p] - self.spp[p] - self.outstanding[p])
            .sum()
    }
}

pub fn ledger_accounting(out: &Path) -> LedgerAccounting {
    use gridlight_master::ledger::{Entry, RECORD, replay};
    use gridlight_master::volume::{Volume, Walker};
    let s = summary(out);
    let (w, h) = (
        s["width"].as_u64().unwrap() as u32,
        s["height"].as_u64().unwrap() as u32,
    );
    let (first, frames) = (
        s["first_frame"].as_u64().unwrap() as u32,
        s["frames"].as_u64().unwrap() as u32,
    );
    let bytes = std::fs::read(out.join("run.ledger")).expect("the run's work ledger");
    let records = &bytes[16..];
    let replayed = replay(records).expect("the ledger replays");
    let v = Volume::new(w, h, frames).unwrap();
    let fv = Volume::new(w, h, 1).unwrap();
    // A walk run's pixels: the volume's walk (MQS) or frame f's 2-D walk (ETPF).
    let cells = |frame: Option<u32>, start: u64, skip: u64, count: u64| {
        let walk = if frame.is_some() { &fv } else { &v };
        let mut wk = Walker::at(walk, start, 0);
        let mut out = Vec::with_capacity(count as usize);
        for k in 0..skip + count {
            let c = wk.next(walk).expect("a run inside the walk");
            if k >= skip {
                let c = match frame {
                    Some(f) => gridlight_master::volume::Voxel { frame: f, ..c },
                    None => c,
                };
                out.push(v.index(c) as usize);
            }
        }
        out
    };
    let n = v.len() as usize;
    let mut new_work: Vec<Vec<(u32, u32)>> = vec![Vec::new(); n];
    let (mut reissued, mut largest_job) = (0u64, 0u64);
    for r in records.chunks(RECORD) {
        if let Some(Entry::Issue(i)) = Entry::decode(r) {
            largest_job = largest_job.max(i.count as u64 * i.spp as u64);
            if i.origin.redo_of.is_some() {
                reissued += 1;
                continue;
            }
            for p in cells(
                i.origin.frame,
                i.origin.start,
                i.origin.skip,
                i.count as u64,
            ) {
                new_work[p].push((i.first_sample, i.spp));
            }
        }
    }
    let mut outstanding = vec![0u64; n];
    for piece in &replayed.pieces {
        for p in cells(piece.frame, piece.start, piece.skip, piece.count) {
            outstanding[p] += piece.spp as u64;
        }
    }
    let plane = w as usize * h as usize;
    let mut spp = vec![0u64; n];
    for f in 0..frames {
        for (k, &x) in frame(out, first + f).channels["spp"].iter().enumerate() {
            spp[f as usize * plane + k] = x as u64;
        }
    }
    let mut handed = vec![0u64; n];
    for p in 0..n {
        let work = &mut new_work[p];
        work.sort_unstable();
        let mut end = 0u64;
        for &(first, count) in work.iter() {
            assert_eq!(
                first as u64, end,
                "pixel {p}: its new work {work:?} is not one run from sample 0"
            );
            end += count as u64;
        }
        assert!(
            spp[p] + outstanding[p] <= end,
            "pixel {p}: {} spp in the EXRs and {} outstanding at the end, but {end} handed out: counted twice",
            spp[p],
            outstanding[p]
        );
        handed[p] = end;
    }
    LedgerAccounting {
        handed,
        outstanding,
        spp,
        reissued,
        records: replayed.records,
        largest_job,
    }
}
