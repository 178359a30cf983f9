//! The master against a hostile machine: a port already taken, a folder it may not write, a store cut
//! short, a disk that is full at the start or fills up while the outputs are written. Each ends in a
//! clear error and leaves what was there before intact; after a full disk, `--resume` writes the outputs
//! from the stored results.
//!
//! The full-disk cases mount a small tmpfs, which needs root (CI runs as root); elsewhere they say so
//! and fall back to a file-size limit where that shows the same thing.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use gridlight_tests::{bin, check_counts, free_port, read_exr, serve_command, worker_command};

const TOKEN: &str = "disk-test-token-0123456789";

fn lock() -> std::sync::MutexGuard<'static, ()> {
    gridlight_tests::one_at_a_time()
}

fn token(dir: &Path) -> PathBuf {
    let p = dir.join("token");
    std::fs::write(&p, TOKEN).unwrap();
    p
}

const NEW: &[&str] = &[
    "--frames",
    "0..24",
    "--width",
    "64",
    "--height",
    "48",
    "--listen",
    "127.0.0.1:0",
];

fn failed_with(o: &Output, needles: &[&str]) -> String {
    let e = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(!o.status.success(), "succeeded: {e}");
    for n in needles {
        assert!(e.contains(n), "the error does not say {n:?}: {e}");
    }
    assert!(!e.contains("panicked"), "{e}");
    e
}

fn hash(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap()
}

/// A tmpfs of `size` mounted for the test's lifetime (None where mounting is not allowed).
struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(at: &Path, size: &str) -> Option<Tmpfs> {
        std::fs::create_dir_all(at).unwrap();
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(at)
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        ok.then(|| Tmpfs(at.to_path_buf()))
    }

    fn resize(&self, size: &str) {
        let st = Command::new("mount")
            .args(["-o", &format!("remount,size={size}")])
            .arg(&self.0)
            .status()
            .unwrap();
        assert!(st.success());
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

#[test]
fn a_port_in_use_is_a_clear_error_before_anything_is_written() {
    let _g = lock();
    let d = tempfile::tempdir().unwrap();
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let out = d.path().join("out");
    let o = serve_command(
        &token(d.path()),
        &out,
        &[
            "--frames", "0..2", "--width", "8", "--height", "8", "--listen", &addr,
        ],
    )
    .output()
    .unwrap();
    failed_with(&o, &[&format!("cannot listen on {addr}"), "in use"]);
    assert!(!out.join("run.store").exists(), "a store was created");
}

#[test]
fn a_folder_the_master_may_not_write_is_a_clear_error() {
    let _g = lock();
    let d = tempfile::tempdir().unwrap();
    let locked = d.path().join("locked");
    std::fs::create_dir(&locked).unwrap();
    let tok = token(d.path());
    let mut c = serve_command(&tok, &locked.join("out"), NEW);
    // Root may write anywhere: run the master as nobody, which may read the token but not write here
    // (std's `uid` switches between fork and exec).
    if is_root() {
        use std::os::unix::fs::PermissionsExt;
        use std::os::unix::process::CommandExt;
        std::fs::set_permissions(d.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
        std::fs::set_permissions(&tok, std::fs::Permissions::from_mode(0o644)).unwrap();
        // nobody may not reach the checkout (a clone in root's home or a 0700 temporary folder): it
        // runs a copy of the binary placed in this world-readable folder instead.
        let master = d.path().join("gridlight-master");
        std::fs::copy(bin("gridlight-master"), &master).unwrap();
        std::fs::set_permissions(&master, std::fs::Permissions::from_mode(0o755)).unwrap();
        let args: Vec<_> = c.get_args().map(|a| a.to_owned()).collect();
        c = Command::new(&master);
        c.args(args)
            .env_remove("RUST_BACKTRACE")
            .stdout(Stdio::null())
            .current_dir(d.path());
        c.uid(65534).gid(65534);
    } else {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&locked, std::fs::Permissions::from_mode(0o555)).unwrap();
    }
    let o = c.output().unwrap();
    failed_with(&o, &["Permission denied", "locked"]);
}

fn is_root() -> bool {
    // /proc/self/status: "Uid: real effective saved fs".
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("Uid:"))
                .and_then(|l| l.split_whitespace().nth(2).map(|u| u == "0"))
        })
        .unwrap_or(false)
}

#[test]
fn a_truncated_store_is_refused_on_resume_and_left_as_it_was() {
    let _g = lock();
    let d = tempfile::tempdir().unwrap();
    let tok = token(d.path());
    let out = d.path().join("out");
    let o = serve_command(&tok, &out, &[NEW, &["--deadline", "2s"]].concat())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let store = out.join("run.store");
    let len = std::fs::metadata(&store).unwrap().len();
    let f = std::fs::OpenOptions::new()
        .write(true)
        .open(&store)
        .unwrap();
    f.set_len(len - 1000).unwrap();
    drop(f);
    let (before, summary) = (hash(&store), hash(&out.join("summary.json")));
    let o = serve_command(&tok, &out, &["--resume", "--listen", "127.0.0.1:0"])
        .output()
        .unwrap();
    failed_with(&o, &["truncated"]);
    assert_eq!(hash(&store), before, "the refused store was changed");
    assert_eq!(hash(&out.join("summary.json")), summary);
}

#[test]
fn a_full_disk_at_the_start_is_a_clear_error_and_leaves_no_store() {
    let _g = lock();
    let d = tempfile::tempdir().unwrap();
    let tok = token(d.path());
    // 64×48×24 needs a 1.2 MB store.
    let small = Tmpfs::mount(&d.path().join("small"), "512k");
    let out = d.path().join("small/out");
    let mut c = serve_command(&tok, &out, &[NEW, &["--deadline", "5s"]].concat());
    if small.is_none() {
        eprintln!(
            "cannot mount a tmpfs (not root?): a 512 KB file-size limit stands in for the disk"
        );
        std::fs::create_dir_all(&out).unwrap();
        let mut sh = Command::new("sh");
        sh.arg("-c")
            .arg("ulimit -f 1024; trap '' XFSZ; exec \"$@\"")
            .arg("sh")
            .arg(c.get_program())
            .args(c.get_args())
            .stdout(Stdio::null());
        c = sh;
    }
    let o = c.output().unwrap();
    failed_with(
        &o,
        &[
            "the store needs 2 MB on disk",
            "choose another output folder",
        ],
    );
    assert!(!out.join("run.store").exists(), "a partial store was left");
}

#[test]
fn a_disk_that_fills_while_outputs_are_written_keeps_the_results_for_resume() {
    let _g = lock();
    let d = tempfile::tempdir().unwrap();
    let tok = token(d.path());
    let Some(disk) = Tmpfs::mount(&d.path().join("disk"), "1600k") else {
        // CI runs as root and must run this; elsewhere say so loudly rather than pass.
        let why = "filling a disk needs a small tmpfs, and mounting one needs root";
        if std::env::var("CI").is_ok_and(|v| v == "true") {
            panic!("{why}: under CI=true this test must run (is CI not root?)");
        }
        eprintln!("DID NOT RUN: {why}");
        return;
    };
    let out = d.path().join("disk/out");
    let port = free_port();
    let listen = format!("127.0.0.1:{port}");
    let master = serve_command(
        &tok,
        &out,
        &[
            "--frames",
            "0..24",
            "--width",
            "64",
            "--height",
            "48",
            "--listen",
            &listen,
            "--deadline",
            "8s",
        ],
    )
    .stderr(Stdio::piped())
    .spawn()
    .unwrap();
    let mut worker = worker_command(&format!("http://{listen}"), &tok, &d.path().join("cache"))
        .spawn()
        .unwrap();
    let o = master.wait_with_output().unwrap();
    let _ = worker.kill();
    let _ = worker.wait();
    failed_with(
        &o,
        &["No space left on device", "frame_", "serve --resume --out"],
    );
    assert!(!out.join("summary.json").exists());
    // What was written is whole: every frame file present reads, no temporary is left.
    for e in std::fs::read_dir(&out).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        assert!(!name.ends_with(".partial"), "{name} left behind");
        if name.ends_with(".exr") {
            let x = read_exr(&p);
            assert_eq!(x.channels["R"].len(), 64 * 48, "{name}");
        }
    }
    // Room again: the same results become the outputs.
    disk.resize("16m");
    let o = serve_command(&tok, &out, &["--resume", "--listen", "127.0.0.1:0"])
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = check_counts(&out);
    assert!(
        s["samples_accepted"].as_u64().unwrap() > 0,
        "the worker's results were lost"
    );
}
