//! The crate layers the architecture promises, checked against `cargo metadata`'s resolved graph:
//! proto at the bottom without GPU or UI crates, renderer and master independent of each other, and egui
//! reachable only from the viewer.

use std::collections::{BTreeMap, BTreeSet};
use std::process::Command;

use serde_json::Value;

/// Package name → the set of every package it depends on, transitively (normal and build edges).
fn transitive_deps() -> BTreeMap<String, BTreeSet<String>> {
    let out = Command::new(env!("CARGO"))
        .args(["metadata", "--format-version", "1", "--locked"])
        .current_dir(gridlight_tests::workspace_root())
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "cargo metadata failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: Value = serde_json::from_slice(&out.stdout).expect("metadata is JSON");

    let name_of: BTreeMap<String, String> = meta["packages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            (
                p["id"].as_str().unwrap().to_owned(),
                p["name"].as_str().unwrap().to_owned(),
            )
        })
        .collect();
    let mut direct: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for node in meta["resolve"]["nodes"].as_array().unwrap() {
        let id = node["id"].as_str().unwrap();
        let deps = node["deps"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|d| {
                d["dep_kinds"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|k| k["kind"].is_null() || k["kind"] == "build")
            })
            .map(|d| d["pkg"].as_str().unwrap().to_owned())
            .collect();
        direct.insert(id.to_owned(), deps);
    }
    let mut result = BTreeMap::new();
    for id in direct.keys() {
        let mut seen = BTreeSet::new();
        let mut stack = vec![id.clone()];
        while let Some(cur) = stack.pop() {
            for d in &direct[&cur] {
                if seen.insert(d.clone()) {
                    stack.push(d.clone());
                }
            }
        }
        result
            .entry(name_of[id].clone())
            .or_insert_with(BTreeSet::new)
            .extend(seen.iter().map(|d| name_of[d].clone()));
    }
    result
}

#[test]
fn crate_layers_hold() {
    let deps = transitive_deps();
    let of = |name: &str| {
        deps.get(name)
            .unwrap_or_else(|| panic!("package {name} is in the workspace"))
    };

    let proto = of("gridlight-proto");
    for banned in [
        "wgpu",
        "egui",
        "eframe",
        "gridlight-renderer",
        "gridlight-master",
        "gridlight-viewer",
    ] {
        assert!(
            !proto.contains(banned),
            "gridlight-proto must not depend on {banned}"
        );
    }
    assert!(
        !of("gridlight-renderer").contains("gridlight-master"),
        "renderer depends on master"
    );
    assert!(
        !of("gridlight-master").contains("gridlight-renderer"),
        "master depends on renderer"
    );
    for name in ["gridlight-renderer", "gridlight-master", "gridlight-proto"] {
        assert!(!of(name).contains("egui"), "{name} must not see egui");
    }
    for dep in ["gridlight-renderer", "gridlight-master"] {
        assert!(
            !of("gridlight-viewer").contains(dep),
            "the viewer talks to the master only through proto"
        );
    }
    // The frame-file contract sits at the bottom beside proto: files only, no GPU, no UI, no wire.
    let frames = of("gridlight-frames");
    for banned in ["wgpu", "egui", "eframe", "tonic"] {
        assert!(
            !frames.contains(banned),
            "gridlight-frames must not depend on {banned}"
        );
    }
    assert!(
        !frames.iter().any(|d| d.starts_with("gridlight-")),
        "gridlight-frames depends on another gridlight crate: {frames:?}"
    );
    // Everyone who writes or reads the frame files does it through it.
    for name in [
        "gridlight-renderer",
        "gridlight-master",
        "gridlight-viewer",
        "gridlight-tests",
    ] {
        assert!(
            of(name).contains("gridlight-frames"),
            "{name} reads or writes frame files without gridlight-frames"
        );
    }
    // The experiments sit above the master (which knows nothing of charts), the binary above both.
    let master = of("gridlight-master");
    for banned in ["gridlight-experiment", "gridlight-master-cli", "plotters"] {
        assert!(
            !master.contains(banned),
            "gridlight-master must not depend on {banned}: experiments and charts sit above it"
        );
    }
    let experiment = of("gridlight-experiment");
    assert!(experiment.contains("gridlight-master") && experiment.contains("gridlight-frames"));
    for banned in ["gridlight-renderer", "wgpu", "egui", "gridlight-master-cli"] {
        assert!(
            !experiment.contains(banned),
            "gridlight-experiment must not depend on {banned}: it starts workers as processes"
        );
    }
    let cli = direct("gridlight-master-cli");
    for needed in ["gridlight-master", "gridlight-experiment"] {
        assert!(
            cli.contains(needed),
            "the gridlight-master binary needs {needed}"
        );
    }
    // Only the frame-file contract decodes EXRs.
    for name in [
        "gridlight-master",
        "gridlight-experiment",
        "gridlight-viewer",
        "gridlight-renderer",
    ] {
        assert!(
            !direct(name).contains("exr"),
            "{name} uses the exr crate itself: frame files go through gridlight-frames"
        );
    }
}

/// The packages `name` lists as its own normal dependencies (not what they pull in).
fn direct(name: &str) -> BTreeSet<String> {
    let manifest = gridlight_tests::workspace_root()
        .join(name.trim_start_matches("gridlight-"))
        .join("Cargo.toml");
    let text = std::fs::read_to_string(&manifest).expect("the package's manifest");
    let deps = text
        .split("[dependencies]")
        .nth(1)
        .unwrap_or("")
        .split("\n[")
        .next()
        .unwrap_or("");
    deps.lines()
        .filter_map(|l| l.split(['=', '.']).next())
        .map(|k| k.trim().to_owned())
        .filter(|k| !k.is_empty() && !k.starts_with('#'))
        .collect()
}

/// Contracts the crates share are written once: the run settings' parsers (frames, number lists,
/// camera paths) in `proto/src/settings.rs`, the Joe–Kuo table in `sobol/src/lib.rs` — no crate keeps
/// its own copy (the copies these replaced).
#[test]
fn shared_definitions_are_written_once() {
    let root = gridlight_tests::workspace_root();
    let mut found = Vec::new();
    let mut stack: Vec<std::path::PathBuf> = [
        "proto",
        "sobol",
        "renderer",
        "master",
        "experiment",
        "master-cli",
        "viewer",
        "frames",
        "tests",
    ]
    .iter()
    .map(|d| root.join(d))
    .collect();
    let defs = [
        ("fn ", "parse_frames", "proto/src/settings.rs"),
        ("fn ", "parse_floats", "proto/src/settings.rs"),
        ("fn ", "parse_camera_path", "proto/src/settings.rs"),
        ("const ", "JOE_KUO", "sobol/src/lib.rs"),
    ];
    while let Some(dir) = stack.pop() {
        for e in std::fs::read_dir(&dir).expect("a source folder") {
            let p = e.unwrap().path();
            if p.is_dir() {
                if !p.ends_with("target") {
                    stack.push(p);
                }
            } else if p.extension().is_some_and(|x| x == "rs") {
                let text = std::fs::read_to_string(&p).unwrap();
                for (kind, name, _) in defs {
                    if text.contains(&format!("{kind}{name}")) {
                        found.push((name, p.strip_prefix(&root).unwrap().to_path_buf()));
                    }
                }
            }
        }
    }
    for (_, name, home) in defs {
        let places: Vec<_> = found.iter().filter(|(n, _)| *n == name).collect();
        assert!(
            places.len() == 1 && places[0].1 == std::path::Path::new(home),
            "{name} should be defined once, in {home}: found in {places:?}"
        );
    }
    // The table's crate sits below the two that share it and depends on nothing.
    let deps = transitive_deps();
    assert!(
        deps["gridlight-sobol"].is_empty(),
        "{:?}",
        deps["gridlight-sobol"]
    );
    for user in ["gridlight-master", "gridlight-renderer"] {
        assert!(
            deps[user].contains("gridlight-sobol"),
            "{user} has its own Sobol table"
        );
    }
}

/// Inside the master, the simulated grid of the experiments sits behind the transport seam
/// (`control/transport.rs`): the services in `serve.rs` build it from its config and call it only
/// through `Transport` and `Grid`, and it never reaches back into `serve.rs` (the one circle the house
/// had).
#[test]
fn the_simulated_grid_sits_behind_the_transport_seam() {
    let control = gridlight_tests::workspace_root().join("master/src/control");
    let read = |f: &str| std::fs::read_to_string(control.join(f)).expect(f);
    for f in ["virtual_grid.rs", "transport.rs", "shared.rs"] {
        assert!(
            !read(f).contains("serve::"),
            "control/{f} reaches into serve.rs: what it needs belongs in shared.rs or transport.rs"
        );
    }
    let serve = read("serve.rs");
    for simulation in [
        "VirtualGrid::",
        "VirtualClock",
        "REAL_WORKER_ID",
        "grid.is_some()",
    ] {
        assert!(
            !serve.contains(simulation),
            "serve.rs handles the simulation itself ({simulation}): it belongs behind the seam"
        );
    }
}
