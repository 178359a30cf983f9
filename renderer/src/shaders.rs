//! The WGSL sources, assembled into one module per kernel stage: `common.wgsl`, the traversal's file
//! (which defines `trace`), then the stage.

use crate::accel::Traversal;

/// The shared declarations every stage starts with.
pub const COMMON: &str = include_str!("../../shaders/common.wgsl");

/// The traversal files, by [`Traversal`]: the software BVH and the driver's acceleration structure.
pub const TRAVERSALS: &[(Traversal, &str, &str)] = &[
    (
        Traversal::Software,
        "traverse_bvh.wgsl",
        include_str!("../../shaders/traverse_bvh.wgsl"),
    ),
    (
        Traversal::RayQuery,
        "traverse_ray_query.wgsl",
        include_str!("../../shaders/traverse_ray_query.wgsl"),
    ),
];

/// Stage files, named after the kernels they hold (pbrt-v4's wavefront stages), with their entry points.
pub const STAGES: &[(&str, &str, &[&str])] = &[
    (
        "generate.wgsl",
        include_str!("../../shaders/generate.wgsl"),
        &["generate"],
    ),
    (
        "intersect.wgsl",
        include_str!("../../shaders/intersect.wgsl"),
        &["intersect"],
    ),
    (
        "escaped.wgsl",
        include_str!("../../shaders/escaped.wgsl"),
        &["escaped"],
    ),
    (
        "shade.wgsl",
        include_str!("../../shaders/shade.wgsl"),
        &["shade"],
    ),
    (
        "shadow.wgsl",
        include_str!("../../shaders/shadow.wgsl"),
        &["shadow"],
    ),
    (
        "accumulate.wgsl",
        include_str!("../../shaders/accumulate.wgsl"),
        &["accumulate"],
    ),
    (
        "prepare.wgsl",
        include_str!("../../shaders/prepare.wgsl"),
        &["prepare_intersect", "prepare_shade", "prepare_shadow"],
    ),
];

/// The complete source of the module for stage file `file` with the software traversal.
pub fn module_source(file: &str) -> String {
    module_source_with(file, Traversal::Software)
}

/// The complete source of the module for stage file `file` with traversal `traversal`. Only the
/// stages that trace (intersect, shadow) take the ray-query file; the others keep the software one,
/// which they never call, so their bindings are the same under both traversals.
pub fn module_source_with(file: &str, traversal: Traversal) -> String {
    let (_, src, _) = STAGES
        .iter()
        .find(|(f, _, _)| *f == file)
        .unwrap_or_else(|| panic!("unknown stage {file}"));
    let traversal = if TRACING_STAGES.contains(&file) {
        traversal
    } else {
        Traversal::Software
    };
    let (_, tfile, tsrc) = TRAVERSALS
        .iter()
        .find(|(t, _, _)| *t == traversal)
        .expect("every traversal has a file");
    // WGSL directives come before any declaration.
    let enable = match traversal {
        Traversal::RayQuery => "enable wgpu_ray_query;\n",
        Traversal::Software => "",
    };
    format!("{enable}{COMMON}\n// ---- {tfile} ----\n{tsrc}\n// ---- {file} ----\n{src}")
}

/// The stages that call `trace`.
pub const TRACING_STAGES: &[&str] = &["intersect.wgsl", "shadow.wgsl"];

/// The renderer's build, as far as pictures go: the crate version and a hash of every WGSL source.
/// Caches of rendered images (the experiments' references) are keyed by it, so a renderer change never
/// serves a stale picture. `gridlight-worker build-id` prints it.
pub fn build_id() -> String {
    let mut all = String::from(COMMON);
    for (_, name, src) in TRAVERSALS {
        all.push_str(name);
        all.push_str(src);
    }
    for (name, src, _) in STAGES {
        all.push_str(name);
        all.push_str(src);
    }
    let hash = gridlight_proto::bundle::sha256_hex(all.as_bytes());
    format!("{}+shaders.{}", env!("CARGO_PKG_VERSION"), &hash[..16])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse_and_validate(src: &str, name: &str) -> (naga::Module, naga::valid::ModuleInfo) {
        let module = naga::front::wgsl::parse_str(src)
            .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(src)));
        let info = naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::all(),
        )
        .validate(&module)
        .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(src)));
        (module, info)
    }

    /// Every `.wgsl` file in `shaders/` is part of a module and every module validates.
    #[test]
    fn every_wgsl_file_validates() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../shaders");
        for entry in std::fs::read_dir(dir).unwrap() {
            let name = entry.unwrap().file_name().into_string().unwrap();
            if name.ends_with(".wgsl") && name != "common.wgsl" {
                assert!(
                    STAGES.iter().any(|(f, _, _)| *f == name)
                        || TRAVERSALS.iter().any(|(_, f, _)| *f == name),
                    "{name} is not listed in STAGES or TRAVERSALS"
                );
            }
        }
        for (traversal, _, _) in TRAVERSALS {
            for (file, _, entries) in STAGES {
                let label = format!("{file} ({traversal:?})");
                let (module, _) = parse_and_validate(&module_source_with(file, *traversal), &label);
                for e in *entries {
                    assert!(
                        module.entry_points.iter().any(|ep| ep.name == *e),
                        "{label} lacks entry point {e}"
                    );
                }
            }
        }
    }

    /// The Rust mirrors in `layout.rs` have the sizes and offsets naga computes for the WGSL structs
    /// (each struct checked in the first module that declares it: the ray-query structs live in the
    /// ray-query traversal's file only).
    #[test]
    fn host_structs_match_wgsl_layout() {
        let modules = [
            parse_and_validate(&module_source("shade.wgsl"), "shade").0,
            parse_and_validate(
                &module_source_with("intersect.wgsl", Traversal::RayQuery),
                "intersect (ray query)",
            )
            .0,
        ];
        let layouters: Vec<naga::proc::Layouter> = modules
            .iter()
            .map(|m| {
                let mut l = naga::proc::Layouter::default();
                l.update(m.to_ctx()).unwrap();
                l
            })
            .collect();
        for (name, size, fields) in crate::layout::reflection() {
            let at = modules
                .iter()
                .position(|m| m.types.iter().any(|(_, t)| t.name.as_deref() == Some(name)))
                .unwrap_or_else(|| panic!("WGSL has no struct {name}"));
            let (module, layouter) = (&modules[at], &layouters[at]);
            let (handle, ty) = module
                .types
                .iter()
                .find(|(_, t)| t.name.as_deref() == Some(name))
                .unwrap_or_else(|| panic!("WGSL has no struct {name}"));
            let naga::TypeInner::Struct { members, span } = &ty.inner else {
                panic!("{name} is not a struct")
            };
            assert_eq!(*span as usize, size, "size of {name}");
            assert_eq!(
                layouter[handle].size as usize, size,
                "layout size of {name}"
            );
            assert_eq!(members.len(), fields.len(), "field count of {name}");
            for (m, (field, offset)) in members.iter().zip(&fields) {
                assert_eq!(m.name.as_deref(), Some(*field), "field order of {name}");
                assert_eq!(m.offset as usize, *offset, "offset of {name}.{field}");
            }
        }
    }
}
