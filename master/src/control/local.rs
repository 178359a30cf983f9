//! Worker processes on this machine, for `gridlight-master run` and experiments: the
//! `gridlight-worker` beside the master's executable, started with the token in its environment (never
//! on a command line), one log file each, and waited for when the run is over.

use std::path::{Path, PathBuf};
use std::time::Duration;

use gridlight_proto::auth::{TOKEN_ENV, Token};
use tokio::process::Child;

/// The worker executable beside the running master, or a message saying how to build it.
pub fn worker_beside_master() -> Result<PathBuf, String> {
    beside_master("gridlight-worker")
}

/// The viewer to open on a local run: `GRIDLIGHT_VIEWER` if set (any program taking the viewer's
/// arguments), else `gridlight-viewer` beside the master.
pub fn viewer_beside_master() -> Result<PathBuf, String> {
    match std::env::var_os(VIEWER_ENV) {
        Some(p) => Ok(PathBuf::from(p)),
        None => beside_master("gridlight-viewer"),
    }
}

pub const VIEWER_ENV: &str = "GRIDLIGHT_VIEWER";

fn beside_master(name: &str) -> Result<PathBuf, String> {
    let exe = std::env::current_exe().map_err(|e| format!("cannot find this executable: {e}"))?;
    let p = exe.with_file_name(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    if p.exists() {
        Ok(p)
    } else {
        Err(format!(
            "{} not found beside the master: build it with `cargo build --release --bins`",
            p.display()
        ))
    }
}

/// Opens the viewer on the live run at `url`; it shows the finished outputs in `out` once they are
/// written. The token goes by environment, never on a command line others can read. The viewer
/// outlives the run: closing it is the animator's call.
pub fn open_viewer(
    viewer: &Path,
    url: &str,
    token: &Token,
    out: &Path,
    log: &Path,
) -> Result<std::process::Child, String> {
    let log_file =
        std::fs::File::create(log).map_err(|e| format!("cannot create {}: {e}", log.display()))?;
    let err = log_file
        .try_clone()
        .map_err(|e| format!("{}: {e}", log.display()))?;
    std::process::Command::new(viewer)
        .args(["--master", url, "--outputs"])
        .arg(out)
        .env(TOKEN_ENV, token.secret())
        .stdin(std::process::Stdio::null())
        .stdout(log_file)
        .stderr(err)
        .spawn()
        .map_err(|e| format!("cannot start the viewer {}: {e}", viewer.display()))
}

/// Started workers; killed if dropped before [`LocalWorkers::wait`].
#[derive(Debug)]
pub struct LocalWorkers {
    children: Vec<Child>,
    logs: PathBuf,
}

impl LocalWorkers {
    /// Starts `n` workers `connect`ing to `url`, named `<name>-<i>`, logging to `logs/worker-<i>.log`.
    pub fn spawn(
        worker: &Path,
        url: &str,
        token: &Token,
        logs: &Path,
        n: usize,
        name: &str,
    ) -> std::io::Result<LocalWorkers> {
        let with_path = |p: &Path, e: std::io::Error| {
            std::io::Error::new(e.kind(), format!("{}: {e}", p.display()))
        };
        std::fs::create_dir_all(logs).map_err(|e| with_path(logs, e))?;
        let mut children = Vec::with_capacity(n);
        for i in 0..n {
            let path = logs.join(format!("worker-{i}.log"));
            let log = std::fs::File::create(&path).map_err(|e| with_path(&path, e))?;
            let err = log.try_clone().map_err(|e| with_path(&path, e))?;
            let child = tokio::process::Command::new(worker)
                .args(["connect", "--master", url, "--name", &format!("{name}-{i}")])
                .env(TOKEN_ENV, token.secret())
                .stdin(std::process::Stdio::null())
                .stdout(log)
                .stderr(err)
                .kill_on_drop(true)
                .spawn()
                .map_err(|e| with_path(worker, e))?;
            children.push(child);
        }
        Ok(LocalWorkers {
            children,
            logs: logs.to_path_buf(),
        })
    }

    pub fn log(&self, i: usize) -> PathBuf {
        self.logs.join(format!("worker-{i}.log"))
    }

    /// Worker `i`, e.g. to notice it exiting early.
    pub fn child(&mut self, i: usize) -> &mut Child {
        &mut self.children[i]
    }

    /// Waits up to 10 s for each worker to exit after the run; warns (naming its log) about one that
    /// failed and kills one that hangs.
    pub async fn wait(self, what: &str) {
        for (i, mut c) in self.children.into_iter().enumerate() {
            match tokio::time::timeout(Duration::from_secs(10), c.wait()).await {
                Ok(Ok(st)) if st.success() => {}
                Ok(Ok(st)) => eprintln!(
                    "warning: worker {i} of {what} exited with {st}; see {}",
                    self.logs.join(format!("worker-{i}.log")).display()
                ),
                _ => {
                    let _ = c.kill().await;
                }
            }
        }
    }
}
