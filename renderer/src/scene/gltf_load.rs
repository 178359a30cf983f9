//! glTF 2.0 (.gltf + .bin + images, or .glb) → [`Asset`]: only what the kernels read.
//!
//! Every problem is reported with the file's path; nothing here panics on bad input.

use std::path::Path;

// glTF URIs are percent-encoded (spaces as %20); the bundle decodes them the same way.
use gridlight_proto::bundle::percent_decode;

use glam::{Mat4, Quat, Vec2, Vec3, Vec4};
use gltf::animation::util::ReadOutputs;

use super::anim::{Animation, Channel, Interpolation, Local, Path as AnimPath, WeightChannel};
use super::deform::{MorphTarget, Skin, SkinWeights, normalised};
use super::{
    AlphaMode, Asset, Image, LightDef, MAX_IMAGE_SIDE, MAX_TRIANGLES, Material, Node, Primitive,
    Projection, SceneError, TexRef, Wrap,
};

/// Extensions a file may require that the renderer understands.
const UNDERSTOOD: &[&str] = &[
    "KHR_materials_emissive_strength",
    "KHR_lights_punctual",
    "KHR_texture_transform",
];
/// Files larger than this are refused before they are read into memory.
const MAX_FILE_BYTES: u64 = 4 << 30;

/// What a caught panic's error says (the property tests and fuzz targets treat it as a failure).
pub const READER_FAILED: &str = "the glTF reader failed on this file";

/// Loads a glTF file. The gltf crate has panicked on malformed files (two such cases are checked
/// before it now); a panic still left in it must not take a worker down, so it becomes this file's
/// error.
pub(crate) fn load(path: &Path) -> Result<Asset, SceneError> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| load_unguarded(path))).unwrap_or_else(
        |p| {
            let msg = p
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_default();
            Err(SceneError::invalid(
                path,
                format!("{READER_FAILED} ({msg}); please report it"),
            ))
        },
    )
}

fn load_unguarded(path: &Path) -> Result<Asset, SceneError> {
    let gltf_err = |source| SceneError::Gltf {
        path: path.to_path_buf(),
        source,
    };
    let meta = std::fs::metadata(path)
        .map_err(|e| SceneError::invalid(path, format!("cannot open: {e}")))?;
    if meta.len() > MAX_FILE_BYTES {
        return Err(SceneError::invalid(
            path,
            format!("{} bytes is larger than the supported 4 GiB", meta.len()),
        ));
    }
    let bytes =
        std::fs::read(path).map_err(|e| SceneError::invalid(path, format!("cannot read: {e}")))?;
    // gltf 1.4.1 subtracts the 12-byte header from a GLB's declared length unchecked (a panic with
    // overflow checks, a wrapped length without; found by fuzz/gltf_file): check it first.
    if bytes.starts_with(b"glTF") {
        let declared = bytes
            .get(8..12)
            .map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")) as usize);
        if !declared.is_some_and(|n| (12..=bytes.len()).contains(&n)) {
            return Err(SceneError::invalid(
                path,
                format!(
                    "GLB header declares {} bytes, the file has {}",
                    declared.map_or("no length".into(), |n| n.to_string()),
                    bytes.len()
                ),
            ));
        }
    }
    // Check required extensions before validation, so that a Draco or meshopt file gets a message that
    // says what to do rather than a validation error about accessors it cannot read.
    if let Ok(unvalidated) = gltf::Gltf::from_slice_without_validation(&bytes) {
        let missing: Vec<&str> = unvalidated
            .extensions_required()
            .filter(|e| !UNDERSTOOD.contains(e))
            .collect();
        if !missing.is_empty() {
            return Err(SceneError::invalid(
                path,
                format!(
                    "requires unsupported extension(s) {} (decompress Draco/meshopt/KTX2 files first, \
                     e.g. with gltf-transform)",
                    missing.join(", ")
                ),
            ));
        }
        // gltf-json 1.4.1's validation indexes the POSITION accessor before checking it exists and
        // panics on a file that names a missing one (found by tests/gltf_properties.rs): check first.
        let root = unvalidated.document.as_json();
        // gltf-json 1.4.1 does not validate animation channels' targets (an unknown path, a node
        // that does not exist) nor an unknown interpolation, and the reader unwraps them (panics;
        // found by tests/gltf_properties.rs): check first.
        use gltf::json::validation::Checked;
        for (ai, a) in root.animations.iter().enumerate() {
            for (ci, ch) in a.channels.iter().enumerate() {
                if ch.target.node.value() >= root.nodes.len() {
                    return Err(SceneError::invalid(
                        path,
                        format!(
                            "animation {ai} channel {ci} targets node {}, the file has {}",
                            ch.target.node.value(),
                            root.nodes.len()
                        ),
                    ));
                }
                if !matches!(ch.target.path, Checked::Valid(_)) {
                    return Err(SceneError::invalid(
                        path,
                        format!("animation {ai} channel {ci}: unknown target path"),
                    ));
                }
            }
            for (si, smp) in a.samplers.iter().enumerate() {
                if !matches!(smp.interpolation, Checked::Valid(_)) {
                    return Err(SceneError::invalid(
                        path,
                        format!("animation {ai} sampler {si}: unknown interpolation"),
                    ));
                }
            }
        }
        for (m, mesh) in root.meshes.iter().enumerate() {
            for (p, prim) in mesh.primitives.iter().enumerate() {
                let pos = gltf::json::validation::Checked::Valid(gltf::Semantic::Positions);
                if let Some(a) = prim.attributes.get(&pos)
                    && a.value() >= root.accessors.len()
                {
                    return Err(SceneError::invalid(
                        path,
                        format!(
                            "mesh {m} primitive {p}: POSITION names accessor {}, the file has {}",
                            a.value(),
                            root.accessors.len()
                        ),
                    ));
                }
            }
        }
    }
    let gltf::Gltf { document, blob } = gltf::Gltf::from_slice(&bytes).map_err(gltf_err)?;
    drop(bytes);
    let base = path.parent().unwrap_or(Path::new("."));
    // Name a missing external file ourselves: the importer's I/O error does not say which one.
    let external = document
        .buffers()
        .filter_map(|b| match b.source() {
            gltf::buffer::Source::Uri(u) => Some(("buffer", b.index(), u)),
            gltf::buffer::Source::Bin => None,
        })
        .chain(document.images().filter_map(|i| match i.source() {
            gltf::image::Source::Uri { uri, .. } => Some(("image", i.index(), uri)),
            gltf::image::Source::View { .. } => None,
        }));
    for (kind, index, uri) in external {
        if uri.starts_with("data:") {
            continue;
        }
        if uri.contains("://") {
            return Err(SceneError::invalid(
                path,
                format!("{kind} {index} refers to '{uri}'; only local files are read"),
            ));
        }
        let decoded = percent_decode(uri);
        if !base.join(&decoded).is_file() {
            return Err(SceneError::invalid(
                path,
                format!("{kind} {index} '{decoded}' not found next to the file"),
            ));
        }
    }
    let buffers = gltf::import_buffers(&document, Some(base), blob).map_err(gltf_err)?;

    let mut asset = Asset {
        path: path.to_path_buf(),
        ..Asset::default()
    };
    asset.images = load_images(path, &document, base, &buffers)?;
    asset.materials = document
        .materials()
        .map(|m| material(&mut asset, &m))
        .collect();
    if let Some(lights) = document.lights() {
        for l in lights {
            let c = Vec3::from(l.color()) * l.intensity();
            let def = match l.kind() {
                gltf::khr_lights_punctual::Kind::Directional => LightDef::Directional(c),
                gltf::khr_lights_punctual::Kind::Point => LightDef::Point(c),
                gltf::khr_lights_punctual::Kind::Spot { .. } => {
                    asset.warn("spot light rendered as a point light (cone falloff not modelled)");
                    LightDef::Point(c)
                }
            };
            asset.lights.push(def);
            if l.range().is_some() {
                asset.warn("KHR_lights_punctual 'range' ignored (pure inverse-square falloff)");
            }
        }
    }
    let mut triangles = 0usize;
    for mesh in document.meshes() {
        let mut prims = Vec::new();
        for (pi, p) in mesh.primitives().enumerate() {
            let where_ = format!(
                "mesh {} ('{}') primitive {pi}",
                mesh.index(),
                mesh.name().unwrap_or("")
            );
            if let Some(prim) = primitive(&mut asset, &buffers, &p, &where_)? {
                triangles += prim.indices.len();
                if triangles > MAX_TRIANGLES {
                    return Err(SceneError::invalid(
                        path,
                        format!("more than {MAX_TRIANGLES} triangles"),
                    ));
                }
                prims.push(prim);
            }
        }
        asset.meshes.push(prims);
        let weights = mesh.weights().map_or_else(Vec::new, <[f32]>::to_vec);
        if weights.iter().any(|w| !w.is_finite()) {
            return Err(SceneError::invalid(
                path,
                format!("mesh {} has non-finite morph target weights", mesh.index()),
            ));
        }
        asset.mesh_weights.push(weights);
    }
    asset.skins = skins(path, &document, &buffers)?;
    for n in document.nodes() {
        let local = match n.transform() {
            gltf::scene::Transform::Matrix { matrix } => {
                Local::Matrix(Mat4::from_cols_array_2d(&matrix))
            }
            gltf::scene::Transform::Decomposed {
                translation,
                rotation,
                scale,
            } => Local::Trs {
                t: translation.into(),
                r: Quat::from_array(rotation).normalize(),
                s: scale.into(),
            },
        };
        let m = match local {
            Local::Matrix(m) => m,
            Local::Trs { t, r, s } => Mat4::from_scale_rotation_translation(s, r, t),
        };
        if !m.is_finite() {
            return Err(SceneError::invalid(
                path,
                format!("node {} has a non-finite transform", n.index()),
            ));
        }
        let weights = n.weights().map(<[f32]>::to_vec);
        if weights
            .as_ref()
            .is_some_and(|w| w.iter().any(|x| !x.is_finite()))
        {
            return Err(SceneError::invalid(
                path,
                format!("node {} has non-finite morph target weights", n.index()),
            ));
        }
        let camera = n.camera().map(|c| match c.projection() {
            gltf::camera::Projection::Perspective(p) => Projection::Perspective { yfov: p.yfov() },
            gltf::camera::Projection::Orthographic(o) => {
                Projection::Orthographic { ymag: o.ymag() }
            }
        });
        if let Some(Projection::Perspective { yfov }) = camera
            && !(yfov > 0.0 && yfov < std::f32::consts::PI)
        {
            return Err(SceneError::invalid(
                path,
                format!("camera on node {} has yfov {yfov}", n.index()),
            ));
        }
        asset.nodes.push(Node {
            local,
            children: n.children().map(|c| c.index()).collect(),
            mesh: n.mesh().map(|m| m.index()),
            camera,
            light: n.light().map(|l| l.index()),
            skin: n.skin().map(|s| s.index()),
            weights,
        });
    }
    asset.roots = match document
        .default_scene()
        .or_else(|| document.scenes().next())
    {
        Some(s) => s.nodes().map(|n| n.index()).collect(),
        None => (0..asset.nodes.len()).collect(),
    };
    for a in document.animations() {
        let mut anim = Animation {
            name: a.name().map(str::to_owned),
            ..Animation::default()
        };
        for ch in a.channels() {
            let reader = ch.reader(|b| buffers.get(b.index()).map(|d| &d.0[..]));
            let path_kind = match ch.target().property() {
                gltf::animation::Property::Translation => Some(AnimPath::Translation),
                gltf::animation::Property::Rotation => Some(AnimPath::Rotation),
                gltf::animation::Property::Scale => Some(AnimPath::Scale),
                gltf::animation::Property::MorphTargetWeights => None,
            };
            let interpolation = match ch.sampler().interpolation() {
                gltf::animation::Interpolation::Linear => Interpolation::Linear,
                gltf::animation::Interpolation::Step => Interpolation::Step,
                gltf::animation::Interpolation::CubicSpline => Interpolation::CubicSpline,
            };
            let bad = |what: &str| {
                SceneError::invalid(path, format!("animation {} channel: {what}", a.index()))
            };
            {
                use gltf::accessor::{DataType as D, Dimensions as Dim};
                let out: (&[D], Dim) = match path_kind {
                    Some(AnimPath::Rotation) => {
                        (&[D::F32, D::I8, D::U8, D::I16, D::U16], Dim::Vec4)
                    }
                    Some(_) => (&[D::F32], Dim::Vec3),
                    None => (&[D::F32, D::I8, D::U8, D::I16, D::U16], Dim::Scalar),
                };
                check_accessor(&ch.sampler().input(), &[D::F32], Dim::Scalar, &buffers)
                    .map_err(|e| bad(&format!("key times: {e}")))?;
                check_accessor(&ch.sampler().output(), out.0, out.1, &buffers)
                    .map_err(|e| bad(&format!("key values: {e}")))?;
            }
            let times: Vec<f32> = reader
                .read_inputs()
                .ok_or_else(|| bad("no key times"))?
                .collect();
            if times.iter().any(|t| !t.is_finite()) || times.windows(2).any(|w| w[1] < w[0]) {
                return Err(bad("key times are not finite and increasing"));
            }
            let per_key = if interpolation == Interpolation::CubicSpline {
                3
            } else {
                1
            };
            let node = ch.target().node().index();
            let Some(path_kind) = path_kind else {
                let values: Vec<f32> =
                    match reader.read_outputs().ok_or_else(|| bad("no key values"))? {
                        ReadOutputs::MorphTargetWeights(w) => w.into_f32().collect(),
                        _ => return Err(bad("weights channel without weights")),
                    };
                let keys = times.len() * per_key;
                if times.is_empty() || values.is_empty() || values.len() % keys != 0 {
                    return Err(bad(&format!(
                        "{} morph weights for {} key times: not a whole number per key",
                        values.len(),
                        times.len()
                    )));
                }
                if values.iter().any(|v| !v.is_finite()) {
                    return Err(bad("non-finite morph weights"));
                }
                anim.weights.push(WeightChannel {
                    node,
                    interpolation,
                    targets: values.len() / keys,
                    times,
                    values,
                });
                continue;
            };
            let values: Vec<Vec4> =
                match reader.read_outputs().ok_or_else(|| bad("no key values"))? {
                    ReadOutputs::Translations(it) | ReadOutputs::Scales(it) => {
                        it.map(|v| Vec3::from(v).extend(0.0)).collect()
                    }
                    ReadOutputs::Rotations(r) => r.into_f32().map(Vec4::from).collect(),
                    ReadOutputs::MorphTargetWeights(_) => {
                        return Err(bad("a transform channel with weights"));
                    }
                };
            if times.is_empty() || values.len() != times.len() * per_key {
                return Err(bad(&format!(
                    "{} key times but {} values",
                    times.len(),
                    values.len()
                )));
            }
            if values.iter().any(|v| !v.is_finite()) {
                return Err(bad("non-finite key values"));
            }
            anim.channels.push(Channel {
                node,
                path: path_kind,
                interpolation,
                times,
                values,
            });
        }
        asset.animations.push(anim);
    }
    Ok(asset)
}

/// The file's skins: joint nodes and inverse bind matrices (identity where the file gives none).
fn skins(
    path: &Path,
    document: &gltf::Document,
    buffers: &[gltf::buffer::Data],
) -> Result<Vec<Skin>, SceneError> {
    use gltf::accessor::{DataType as D, Dimensions as Dim};
    let mut out = Vec::new();
    for skin in document.skins() {
        let bad =
            |what: String| SceneError::invalid(path, format!("skin {}: {what}", skin.index()));
        let joints: Vec<usize> = skin.joints().map(|j| j.index()).collect();
        if joints.is_empty() {
            return Err(bad("has no joints".into()));
        }
        let inverse_bind = match skin.inverse_bind_matrices() {
            None => vec![Mat4::IDENTITY; joints.len()],
            Some(a) => {
                check_accessor(&a, &[D::F32], Dim::Mat4, buffers)
                    .map_err(|e| bad(format!("inverse bind matrices: {e}")))?;
                if a.count() < joints.len() {
                    return Err(bad(format!(
                        "{} inverse bind matrices for {} joints",
                        a.count(),
                        joints.len()
                    )));
                }
                let m: Vec<Mat4> = skin
                    .reader(|b| buffers.get(b.index()).map(|d| &d.0[..]))
                    .read_inverse_bind_matrices()
                    .ok_or_else(|| bad("inverse bind matrices cannot be read".into()))?
                    .take(joints.len())
                    .map(|m| Mat4::from_cols_array_2d(&m))
                    .collect();
                if m.iter().any(|m| !m.is_finite()) {
                    return Err(bad("non-finite inverse bind matrices".into()));
                }
                m
            }
        };
        out.push(Skin {
            joints,
            inverse_bind,
        });
    }
    Ok(out)
}

fn load_images(
    path: &Path,
    document: &gltf::Document,
    base: &Path,
    buffers: &[gltf::buffer::Data],
) -> Result<Vec<Image>, SceneError> {
    let mut out = Vec::new();
    for img in document.images() {
        let name = match img.source() {
            gltf::image::Source::Uri { uri, .. } if !uri.starts_with("data:") => {
                format!("image {} ('{uri}')", img.index())
            }
            _ => format!("image {}", img.index()),
        };
        let data = gltf::image::Data::from_source(img.source(), Some(base), buffers)
            .map_err(|e| SceneError::invalid(path, format!("{name}: {e}")))?;
        if data.width == 0
            || data.height == 0
            || data.width > MAX_IMAGE_SIDE
            || data.height > MAX_IMAGE_SIDE
        {
            return Err(SceneError::invalid(
                path,
                format!(
                    "{name} is {}x{}; sides must be 1..={MAX_IMAGE_SIDE}",
                    data.width, data.height
                ),
            ));
        }
        out.push(Image {
            width: data.width,
            height: data.height,
            texels: to_rgba8(&data),
        });
    }
    Ok(out)
}

/// Any decoded glTF image format → packed RGBA8 (16-bit and float images are quantised).
fn to_rgba8(d: &gltf::image::Data) -> Vec<u32> {
    use gltf::image::Format as F;
    let (channels, bytes_per) = match d.format {
        F::R8 => (1, 1),
        F::R8G8 => (2, 1),
        F::R8G8B8 => (3, 1),
        F::R8G8B8A8 => (4, 1),
        F::R16 => (1, 2),
        F::R16G16 => (2, 2),
        F::R16G16B16 => (3, 2),
        F::R16G16B16A16 => (4, 2),
        F::R32G32B32FLOAT => (3, 4),
        F::R32G32B32A32FLOAT => (4, 4),
    };
    let texel = channels * bytes_per;
    d.pixels
        .chunks_exact(texel)
        .map(|px| {
            let ch = |c: usize| -> u32 {
                let b = &px[c * bytes_per..(c + 1) * bytes_per];
                match bytes_per {
                    1 => b[0] as u32,
                    2 => (u16::from_le_bytes([b[0], b[1]]) >> 8) as u32,
                    _ => {
                        (f32::from_le_bytes([b[0], b[1], b[2], b[3]]).clamp(0.0, 1.0) * 255.0 + 0.5)
                            as u32
                    }
                }
            };
            let (r, g, b, a) = match channels {
                1 => (ch(0), ch(0), ch(0), 255),
                2 => (ch(0), ch(0), ch(0), ch(1)),
                3 => (ch(0), ch(1), ch(2), 255),
                _ => (ch(0), ch(1), ch(2), ch(3)),
            };
            r | (g << 8) | (b << 16) | (a << 24)
        })
        .collect()
}

fn tex_ref(asset: &mut Asset, info: gltf::texture::Info<'_>) -> Option<TexRef> {
    let tex = info.texture();
    let image = tex.source().index() as u32;
    if image as usize >= asset.images.len() {
        return None;
    }
    let mut tex_coord = info.tex_coord();
    let mut uv_transform = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
    if let Some(t) = info.texture_transform() {
        let [ox, oy] = t.offset();
        let [sx, sy] = t.scale();
        let (s, c) = t.rotation().sin_cos();
        // T · R · S, with glTF's rotation sign convention.
        uv_transform = [[c * sx, s * sy, ox], [-s * sx, c * sy, oy]];
        if let Some(tc) = t.tex_coord() {
            tex_coord = tc;
        }
    }
    if tex_coord != 0 {
        asset.warn("textures on TEXCOORD_1 or higher read TEXCOORD_0 (only one UV set is loaded)");
    }
    let s = tex.sampler();
    let wrap = |w| match w {
        gltf::texture::WrappingMode::ClampToEdge => Wrap::Clamp,
        gltf::texture::WrappingMode::MirroredRepeat => Wrap::Mirror,
        gltf::texture::WrappingMode::Repeat => Wrap::Repeat,
    };
    Some(TexRef {
        image,
        wrap_s: wrap(s.wrap_s()),
        wrap_t: wrap(s.wrap_t()),
        nearest: s.mag_filter() == Some(gltf::texture::MagFilter::Nearest),
        uv_transform,
    })
}

fn material(asset: &mut Asset, m: &gltf::Material<'_>) -> Material {
    let pbr = m.pbr_metallic_roughness();
    if m.normal_texture().is_some() {
        asset.warn("normal maps ignored (interpolated vertex normals are used)");
    }
    if m.occlusion_texture().is_some() {
        asset.warn("occlusion textures ignored (the path tracer computes occlusion)");
    }
    let strength = m.emissive_strength().unwrap_or(1.0);
    Material {
        name: m.name().unwrap_or("unnamed").to_owned(),
        base_color: pbr.base_color_factor(),
        base_color_tex: pbr.base_color_texture().and_then(|i| tex_ref(asset, i)),
        metallic: pbr.metallic_factor(),
        roughness: pbr.roughness_factor(),
        metallic_roughness_tex: pbr
            .metallic_roughness_texture()
            .and_then(|i| tex_ref(asset, i)),
        emissive: m.emissive_factor().map(|e| e * strength),
        emissive_tex: m.emissive_texture().and_then(|i| tex_ref(asset, i)),
        alpha: match m.alpha_mode() {
            gltf::material::AlphaMode::Opaque => AlphaMode::Opaque,
            gltf::material::AlphaMode::Mask => AlphaMode::Mask(m.alpha_cutoff().unwrap_or(0.5)),
            gltf::material::AlphaMode::Blend => AlphaMode::Blend,
        },
        double_sided: m.double_sided(),
    }
}

/// An accessor the loader reads: of an expected type, non-empty, and every byte it names inside its
/// buffer view and buffer (sparse parts too), with checked arithmetic.
fn check_accessor(
    a: &gltf::Accessor<'_>,
    types: &[gltf::accessor::DataType],
    dims: gltf::accessor::Dimensions,
    buffers: &[gltf::buffer::Data],
) -> Result<(), String> {
    if !types.contains(&a.data_type()) || a.dimensions() != dims {
        return Err(format!(
            "{:?} {:?}, expected {dims:?} of {types:?}",
            a.dimensions(),
            a.data_type()
        ));
    }
    if a.count() == 0 {
        return Err("no elements".into());
    }
    // The byte range [offset, offset + stride·(count−1) + elem) must lie in the view, the view in its buffer.
    let fits = |view: gltf::buffer::View<'_>, offset: usize, count: usize, elem: usize| {
        let stride = view.stride().unwrap_or(elem);
        let end = stride
            .checked_mul(count - 1)
            .and_then(|x| x.checked_add(elem))
            .and_then(|x| x.checked_add(offset));
        let view_end = view.offset().checked_add(view.length());
        let buffer = buffers.get(view.buffer().index()).map(|d| d.0.len());
        match (end, view_end, buffer) {
            (Some(e), Some(ve), Some(b)) if e <= view.length() && ve <= b && stride >= elem => {
                Ok(())
            }
            _ => Err(format!(
                "{count} elements of {elem} bytes from offset {offset} do not fit buffer view {}",
                view.index()
            )),
        }
    };
    if let Some(v) = a.view() {
        fits(v, a.offset(), a.count(), a.size())?;
    }
    if let Some(sp) = a.sparse() {
        if sp.count() == 0 || sp.count() > a.count() {
            return Err(format!("{} sparse elements for {}", sp.count(), a.count()));
        }
        let i = sp.indices();
        fits(i.view(), i.offset(), sp.count(), i.index_type().size())?;
        let v = sp.values();
        fits(v.view(), v.offset(), sp.count(), a.size())?;
    }
    Ok(())
}

fn primitive(
    asset: &mut Asset,
    buffers: &[gltf::buffer::Data],
    p: &gltf::Primitive<'_>,
    where_: &str,
) -> Result<Option<Primitive>, SceneError> {
    use gltf::mesh::Mode;
    let path = asset.path.clone();
    let bad = |what: String| SceneError::invalid(&path, format!("{where_}: {what}"));
    if !matches!(
        p.mode(),
        Mode::Triangles | Mode::TriangleStrip | Mode::TriangleFan
    ) {
        asset.warn(format!(
            "{:?} primitives ignored (only triangles are rendered)",
            p.mode()
        ));
        return Ok(None);
    }
    // gltf 1.4.1 reads accessors trusting their types, counts and ranges (an index accessor of floats
    // reaches an `unreachable!`, a count of 0 underflows): check every one this primitive reads.
    use gltf::accessor::{DataType as D, Dimensions as Dim};
    let attr = |s: gltf::Semantic| p.get(&s);
    let checks = [
        (
            "POSITION",
            attr(gltf::Semantic::Positions),
            &[D::F32][..],
            Dim::Vec3,
        ),
        (
            "NORMAL",
            attr(gltf::Semantic::Normals),
            &[D::F32][..],
            Dim::Vec3,
        ),
        (
            "TEXCOORD_0",
            attr(gltf::Semantic::TexCoords(0)),
            &[D::F32, D::U8, D::U16][..],
            Dim::Vec2,
        ),
        (
            "indices",
            p.indices(),
            &[D::U8, D::U16, D::U32][..],
            Dim::Scalar,
        ),
        (
            "JOINTS_0",
            attr(gltf::Semantic::Joints(0)),
            &[D::U8, D::U16][..],
            Dim::Vec4,
        ),
        (
            "WEIGHTS_0",
            attr(gltf::Semantic::Weights(0)),
            &[D::F32, D::U8, D::U16][..],
            Dim::Vec4,
        ),
    ];
    for (what, acc, types, dims) in checks {
        if let Some(a) = acc {
            check_accessor(&a, types, dims, buffers)
                .map_err(|e| bad(format!("{what} (accessor {}): {e}", a.index())))?;
        }
    }
    let reader = p.reader(|b| buffers.get(b.index()).map(|d| &d.0[..]));
    let Some(positions) = reader.read_positions() else {
        return Err(bad("has no POSITION attribute".into()));
    };
    let positions: Vec<Vec3> = positions.map(Vec3::from).collect();
    if let Some(i) = positions.iter().position(|v| !v.is_finite()) {
        return Err(bad(format!(
            "vertex {i} has a non-finite position {:?}",
            positions[i]
        )));
    }
    let n = positions.len();
    let normals: Option<Vec<Vec3>> = reader.read_normals().map(|it| it.map(Vec3::from).collect());
    if let Some(ns) = &normals {
        if ns.len() != n {
            return Err(bad(format!("{} normals for {n} positions", ns.len())));
        }
        if ns.iter().any(|v| !v.is_finite()) {
            return Err(bad("non-finite normals".into()));
        }
    }
    let uvs: Option<Vec<Vec2>> = reader
        .read_tex_coords(0)
        .map(|t| t.into_f32().map(Vec2::from).collect());
    if let Some(uv) = &uvs
        && (uv.len() != n || uv.iter().any(|v| !v.is_finite()))
    {
        return Err(bad(
            "TEXCOORD_0 does not match POSITION or is not finite".into()
        ));
    }
    let skin = skin_weights(p, buffers, n).map_err(bad)?;
    let targets = morph_targets(p, buffers, n).map_err(bad)?;
    if normals.is_none() && targets.iter().any(|t| t.normals.is_some()) {
        asset.warn(
            "morph target normals ignored on primitives without NORMAL (geometric normals are used)",
        );
    }
    let flat: Vec<u32> = match reader.read_indices() {
        Some(i) => i.into_u32().collect(),
        None => (0..n as u32).collect(),
    };
    if let Some(&i) = flat.iter().find(|&&i| i as usize >= n) {
        return Err(bad(format!("index {i} is out of range for {n} vertices")));
    }
    let tris: Vec<[u32; 3]> = match p.mode() {
        Mode::Triangles => flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        Mode::TriangleStrip => (0..flat.len().saturating_sub(2))
            .map(|k| {
                if k % 2 == 0 {
                    [flat[k], flat[k + 1], flat[k + 2]]
                } else {
                    [flat[k], flat[k + 2], flat[k + 1]]
                }
            })
            .collect(),
        _ => (1..flat.len().saturating_sub(1))
            .map(|k| [flat[0], flat[k], flat[k + 1]])
            .collect(),
    };
    let before = tris.len();
    // A deformable primitive keeps its triangles flat in the bind pose: a pose may open them (and
    // one that closes them is never hit).
    let deformable = skin.is_some() || !targets.is_empty();
    let indices: Vec<[u32; 3]> = tris
        .into_iter()
        .filter(|t| {
            let [a, b, c] = t.map(|i| positions[i as usize]);
            deformable || (b - a).cross(c - a).length_squared() > 0.0
        })
        .collect();
    if indices.len() < before {
        asset.warn(format!(
            "{} degenerate (zero-area) triangles skipped",
            before - indices.len()
        ));
    }
    if indices.is_empty() {
        return Ok(None);
    }
    let material = p.material().index().map_or(u32::MAX, |i| i as u32);
    Ok(Some(Primitive {
        positions,
        normals,
        uvs,
        indices,
        material,
        skin,
        targets,
    }))
}

/// JOINTS_0 and WEIGHTS_0, both or neither, one per vertex, the weights normalised.
fn skin_weights(
    p: &gltf::Primitive<'_>,
    buffers: &[gltf::buffer::Data],
    n: usize,
) -> Result<Option<SkinWeights>, String> {
    let reader = p.reader(|b| buffers.get(b.index()).map(|d| &d.0[..]));
    if p.get(&gltf::Semantic::Joints(1)).is_some() {
        return Err("JOINTS_1/WEIGHTS_1 (more than four joints a vertex) are not supported".into());
    }
    let (joints, weights) = match (reader.read_joints(0), reader.read_weights(0)) {
        (None, None) => return Ok(None),
        (Some(j), Some(w)) => (
            j.into_u16().collect::<Vec<_>>(),
            w.into_f32().collect::<Vec<_>>(),
        ),
        (Some(_), None) => return Err("JOINTS_0 without WEIGHTS_0".into()),
        (None, Some(_)) => return Err("WEIGHTS_0 without JOINTS_0".into()),
    };
    if joints.len() != n || weights.len() != n {
        return Err(format!(
            "{} JOINTS_0 and {} WEIGHTS_0 for {n} positions",
            joints.len(),
            weights.len()
        ));
    }
    let weights = weights
        .into_iter()
        .enumerate()
        .map(|(i, w)| {
            normalised(w).ok_or_else(|| {
                format!("vertex {i} has joint weights {w:?}: negative, non-finite or all zero")
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Some(SkinWeights { joints, weights }))
}

/// The primitive's morph targets: POSITION and NORMAL displacements, one per vertex each.
fn morph_targets(
    p: &gltf::Primitive<'_>,
    buffers: &[gltf::buffer::Data],
    n: usize,
) -> Result<Vec<MorphTarget>, String> {
    let reader = p.reader(|b| buffers.get(b.index()).map(|d| &d.0[..]));
    use gltf::accessor::{DataType as D, Dimensions as Dim};
    for (k, t) in p.morph_targets().enumerate() {
        for (what, a) in [
            ("POSITION", t.positions()),
            ("NORMAL", t.normals()),
            // Not used, but the reader builds its iterator all the same.
            ("TANGENT", t.tangents()),
        ] {
            if let Some(a) = a {
                check_accessor(&a, &[D::F32], Dim::Vec3, buffers)
                    .map_err(|e| format!("morph target {k} {what}: {e}"))?;
                if a.count() != n {
                    return Err(format!(
                        "morph target {k} {what} has {} elements for {n} positions",
                        a.count()
                    ));
                }
            }
        }
    }
    let finite = |v: &Option<Vec<Vec3>>| v.as_ref().is_none_or(|v| v.iter().all(|x| x.is_finite()));
    reader
        .read_morph_targets()
        .enumerate()
        .map(|(k, (pos, nor, _tangents))| {
            let t = MorphTarget {
                positions: pos.map(|it| it.map(Vec3::from).collect()),
                normals: nor.map(|it| it.map(Vec3::from).collect()),
            };
            if !finite(&t.positions) || !finite(&t.normals) {
                return Err(format!("morph target {k} has non-finite displacements"));
            }
            Ok(t)
        })
        .collect()
}
