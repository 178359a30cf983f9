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
