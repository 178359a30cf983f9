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
/// (`control/transport.rs`): the server is handed a `Grid` (the experiments build the simulated one)
/// and calls it only through `Grid` and `Transport`, and it never reaches back into `serve.rs`.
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
        "SimulatedGrid",
        "VirtualGridConfig",
        "virtual_grid::",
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

/// Inside the master, every file stands on a floor and reaches only down or across, never up, and
/// no two files reach each other round a circle: the plain data the schedulers, ledger and store
/// exchange at the bottom (jobs, replays, run keys, estimates); the decisions above it (volume,
/// walks, schedulers, faults, clocks); persistence above them (store, ledger, peek); the outputs
/// above persistence; the control plane on top. A new file must be given its floor here.
///
/// References are every `crate::` and `super::` path in a file's code (comments and its
/// `#[cfg(test)]` part left out), resolved to the deepest module file they name. A folder's
/// `mod.rs` declaring and re-exporting its own children is not counted as reaching them.
#[test]
fn master_files_stand_in_floors_without_circles() {
    let src = gridlight_tests::workspace_root().join("master/src");
    // (file or folder under master/src, floor)
    const FLOORS: &[(&str, u8, &str)] = &[
        ("job.rs", 0, "data"),
        ("keys.rs", 0, "data"),
        ("estimates.rs", 0, "data"),
        ("volume.rs", 1, "decisions"),
        ("walk.rs", 1, "decisions"),
        ("clock.rs", 1, "decisions"),
        ("fault.rs", 1, "decisions"),
        ("sched/", 1, "decisions"),
        ("store/", 2, "persistence"),
        ("ledger.rs", 2, "persistence"),
        ("peek.rs", 2, "persistence"),
        ("recon.rs", 3, "outputs"),
        ("run.rs", 3, "outputs"),
        ("control/", 4, "control"),
        ("lib.rs", 5, "the crate root"),
    ];
    let floor_of = |rel: &str| {
        FLOORS
            .iter()
            .find(|(p, _, _)| rel == *p || (p.ends_with('/') && rel.starts_with(p)))
            .map(|&(_, f, name)| (f, name))
            .unwrap_or_else(|| panic!("master/src/{rel} has no floor: give it one in this test"))
    };

    // Every module file, by its path of module names.
    let mut files: BTreeMap<Vec<String>, String> = BTreeMap::new();
    let mut stack = vec![src.clone()];
    while let Some(dir) = stack.pop() {
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "rs") {
                let rel = p
                    .strip_prefix(&src)
                    .unwrap()
                    .to_string_lossy()
                    .replace('\\', "/");
                let mut module: Vec<String> = rel
                    .trim_end_matches(".rs")
                    .split('/')
                    .map(str::to_owned)
                    .collect();
                if module.last().is_some_and(|m| m == "mod" || m == "lib") {
                    module.pop();
                }
                files.insert(module, rel);
            }
        }
    }
    assert!(files.len() > 20, "found the master's files: {files:?}");

    // file → files it reaches.
    let mut edges: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for (module, rel) in &files {
        let text = std::fs::read_to_string(src.join(rel)).unwrap();
        let code: String = text
            .split("#[cfg(test)]")
            .next()
            .unwrap()
            .lines()
            .map(|l| l.split("//").next().unwrap())
            .collect::<Vec<_>>()
            .join("\n");
        // The module `super` names from this file: a mod.rs is its folder's module.
        let is_folder = rel.ends_with("mod.rs") || rel == "lib.rs";
        let parent: Vec<String> = if is_folder || module.is_empty() {
            module
                .iter()
                .take(module.len().saturating_sub(1))
                .cloned()
                .collect()
        } else {
            module[..module.len() - 1].to_vec()
        };
        let mut targets = BTreeSet::new();
        for (prefix, base) in [("crate::", Vec::new()), ("super::", parent.clone())] {
            for (i, _) in code.match_indices(prefix) {
                // `super::super::` and the like: not used in the master.
                let before = code[..i].chars().last().unwrap_or(' ');
                if before.is_alphanumeric() || before == '_' || before == ':' {
                    continue;
                }
                for path in expand(&code[i + prefix.len()..]) {
                    let mut full = base.clone();
                    full.extend(path);
                    // The deepest module file the path names.
                    let target = (0..=full.len())
                        .rev()
                        .find_map(|n| files.get(&full[..n].to_vec()))
                        .unwrap();
                    targets.insert(target.clone());
                }
            }
        }
        targets.remove(rel);
        if is_folder {
            // Its own children: declarations and re-exports.
            targets.retain(|t| {
                let dir = rel.trim_end_matches("mod.rs").trim_end_matches("lib.rs");
                !(t.starts_with(dir) && t[dir.len()..].split('/').count() == 1)
                    && !(t.starts_with(dir) && t[dir.len()..].ends_with("/mod.rs"))
            });
        }
        edges.insert(rel.clone(), targets);
    }

    let mut upward = Vec::new();
    for (from, tos) in &edges {
        let (f, fname) = floor_of(from);
        for to in tos {
            let (t, tname) = floor_of(to);
            if t > f {
                upward.push(format!("{from} ({fname}) → {to} ({tname})"));
            }
        }
    }
    assert!(
        upward.is_empty(),
        "files reach up a floor:\n{}",
        upward.join("\n")
    );

    // No circles: a depth-first search that meets a file on its own path has found one.
    fn visit(
        n: &str,
        edges: &BTreeMap<String, BTreeSet<String>>,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
        circles: &mut Vec<String>,
    ) {
        if let Some(k) = path.iter().position(|p| p == n) {
            circles.push(format!("{} → {n}", path[k..].join(" → ")));
            return;
        }
        if !done.insert(n.to_owned()) {
            return;
        }
        path.push(n.to_owned());
        for m in &edges[n] {
            visit(m, edges, path, done, circles);
        }
        path.pop();
    }
    let (mut done, mut circles) = (BTreeSet::new(), Vec::new());
    for n in edges.keys() {
        visit(n, &edges, &mut Vec::new(), &mut done, &mut circles);
    }
    assert!(
        circles.is_empty(),
        "files reach each other round a circle:\n{}",
        circles.join("\n")
    );
}

/// The module paths a reference names, from just after its `crate::` or `super::`: `a::b::C` is one,
/// `a::{b::C, d}` two, `{a, b::*}` two.
fn expand(rest: &str) -> Vec<Vec<String>> {
    fn ident(s: &str) -> (&str, &str) {
        let end = s
            .find(|c: char| !(c.is_alphanumeric() || c == '_'))
            .unwrap_or(s.len());
        (&s[..end], &s[end..])
    }
    fn paths(mut s: &str, prefix: Vec<String>, out: &mut Vec<Vec<String>>) -> usize {
        let start = s.len();
        let mut path = prefix;
        loop {
            s = s.trim_start();
            if let Some(inner) = s.strip_prefix('{') {
                // Each item of the group, to its matching brace.
                let mut rest = inner;
                loop {
                    rest = rest.trim_start();
                    if let Some(r) = rest.strip_prefix('}') {
                        rest = r;
                        break;
                    }
                    let used = paths(rest, path.clone(), out);
                    rest = rest[used..].trim_start();
                    if let Some(r) = rest.strip_prefix(',') {
                        rest = r;
                    }
                }
                return start - rest.len();
            }
            if let Some(r) = s.strip_prefix('*') {
                out.push(path);
                return start - r.len();
            }
            let (id, r) = ident(s);
            if id.is_empty() {
                out.push(path);
                return start - s.len();
            }
            path.push(id.to_owned());
            s = r;
            match s.strip_prefix("::") {
                Some(r) => s = r,
                None => {
                    out.push(path);
                    // `a as b` and the like end at the group's comma or brace.
                    let end = s.find([',', '}', ';', '\n']).unwrap_or(s.len());
                    return start - (s.len() - end);
                }
            }
        }
    }
    let mut out = Vec::new();
    paths(rest, Vec::new(), &mut out);
    out
}
