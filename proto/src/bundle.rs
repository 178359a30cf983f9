//! A scene as one blob: the `.gltf`/`.glb` and every external file it references, addressed by the
//! SHA-256 of the blob. The master builds it from the scene path it was given; a worker downloads it in
//! chunks, checks the hash, and unpacks it under its cache folder.
//!
//! ```text
//! "GLBUNDL1"  u32 file count
//! per file:   u32 name length, name (UTF-8, relative, '/'-separated), u64 length, bytes
//! ```
//!
//! Names are checked on both sides ([`check_name`]): relative, no `..`, no empty or `.` components, no
//! backslashes or control characters, so nothing from the network can reach outside the cache folder.

use std::path::{Component, Path, PathBuf};

use sha2::{Digest, Sha256};

const MAGIC: &[u8; 8] = b"GLBUNDL1";
/// Bundles larger than this are refused (a scene for a desktop grid, not a film archive).
pub const MAX_BUNDLE_BYTES: u64 = 4 << 30;
const MAX_FILES: u32 = 65_536;

#[derive(Debug, thiserror::Error)]
pub enum BundleError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {problem}")]
    Scene { path: PathBuf, problem: String },
    #[error("bundle entry name {0:?} is not a safe relative path")]
    BadName(String),
    #[error("damaged scene bundle: {0}")]
    Damaged(String),
}

/// The files of a scene, by relative name.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Bundle {
    pub files: Vec<(String, Vec<u8>)>,
}

/// Hex SHA-256.
pub fn sha256_hex(bytes: &[u8]) -> String {
    let d = Sha256::digest(bytes);
    d.iter().map(|b| format!("{b:02x}")).collect()
}

/// A bundle entry name must be a plain relative path.
pub fn check_name(name: &str) -> Result<(), BundleError> {
    let bad = || BundleError::BadName(name.to_owned());
    if name.is_empty()
        || name.len() > 1024
        || name.contains('\\')
        || name.chars().any(|c| c.is_control())
        || name.starts_with('/')
    {
        return Err(bad());
    }
    for part in name.split('/') {
        if part.is_empty() || part == "." || part == ".." {
            return Err(bad());
        }
    }
    if Path::new(name)
        .components()
        .any(|c| !matches!(c, Component::Normal(_)))
    {
        return Err(bad());
    }
    Ok(())
}

impl Bundle {
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::new();
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&(self.files.len() as u32).to_le_bytes());
        for (name, data) in &self.files {
            out.extend_from_slice(&(name.len() as u32).to_le_bytes());
            out.extend_from_slice(name.as_bytes());
            out.extend_from_slice(&(data.len() as u64).to_le_bytes());
            out.extend_from_slice(data);
        }
        out
    }

    pub fn decode(bytes: &[u8]) -> Result<Bundle, BundleError> {
        Ok(Bundle {
            files: entries(bytes)?
                .into_iter()
                .map(|(n, d)| (n.to_owned(), d.to_vec()))
                .collect(),
        })
    }

    /// The bundle of a glTF scene: the file itself (as its file name) and every relative buffer and
    /// image URI it references. `data:` URIs stay inside the file; absolute `file:` URIs and URIs that
    /// climb out of the scene's folder are refused, because a worker could not place them.
    pub fn from_gltf(path: &Path) -> Result<(Bundle, String), BundleError> {
        let io = |source| BundleError::Io {
            path: path.to_path_buf(),
            source,
        };
        let scene_err = |problem: String| BundleError::Scene {
            path: path.to_path_buf(),
            problem,
        };
        let bytes = std::fs::read(path).map_err(io)?;
        let entry = path
            .file_name()
            .and_then(|n| n.to_str())
            .ok_or_else(|| scene_err("the file name is not UTF-8".into()))?
            .to_owned();
        check_name(&entry)?;
        let json = gltf_json_chunk(&bytes).map_err(scene_err)?;
        let doc: serde_json::Value =
            serde_json::from_slice(json).map_err(|e| scene_err(format!("not glTF JSON: {e}")))?;
        let mut names: Vec<String> = Vec::new();
        for key in ["buffers", "images"] {
            for item in doc
                .get(key)
                .and_then(|v| v.as_array())
                .into_iter()
                .flatten()
            {
                let Some(uri) = item.get("uri").and_then(|u| u.as_str()) else {
                    continue;
                };
                if uri.starts_with("data:") {
                    continue;
                }
                if uri.contains(':') {
                    return Err(scene_err(format!(
                        "URI {uri:?} is not relative to the scene: workers cannot be given it"
                    )));
                }
                let name = percent_decode(uri);
                check_name(&name).map_err(|_| {
                    scene_err(format!(
                        "URI {uri:?} leaves the scene's folder: workers cannot be given it"
                    ))
                })?;
                if name != entry && !names.contains(&name) {
                    names.push(name);
                }
            }
        }
        let base = path.parent().unwrap_or(Path::new("."));
        let mut files = vec![(entry.clone(), bytes)];
        for n in names {
            let p = base.join(&n);
            let data = std::fs::read(&p).map_err(|source| BundleError::Io { path: p, source })?;
            files.push((n, data));
        }
        let total: u64 = files.iter().map(|(_, d)| d.len() as u64).sum();
        if total > MAX_BUNDLE_BYTES {
            return Err(scene_err(format!(
                "{total} bytes of scene files exceed the {MAX_BUNDLE_BYTES}-byte limit"
            )));
        }
        Ok((Bundle { files }, entry))
    }

    /// Writes the files under `dir` (created), each name checked again; returns nothing on the first
    /// problem, leaving what was written for the caller to remove.
    pub fn unpack_into(&self, dir: &Path) -> Result<(), BundleError> {
        for (name, data) in &self.files {
            write_entry(dir, name, data)?;
        }
        Ok(())
    }
}

/// The files of an encoded bundle as slices of it: the whole bundle is checked (names, lengths, no
/// trailing bytes) before anything is returned, and nothing is copied.
pub fn entries(bytes: &[u8]) -> Result<Vec<(&str, &[u8])>, BundleError> {
    let dmg = |m: &str| BundleError::Damaged(m.to_owned());
    let mut at = 0usize;
    let mut take = |n: usize| -> Result<&[u8], BundleError> {
        let end = at.checked_add(n).filter(|&e| e <= bytes.len());
        let end = end.ok_or_else(|| dmg("truncated"))?;
        let s = &bytes[at..end];
        at = end;
        Ok(s)
    };
    if take(8)? != MAGIC {
        return Err(dmg("not a gridlight scene bundle"));
    }
    let count = u32::from_le_bytes(take(4)?.try_into().unwrap());
    if count > MAX_FILES {
        return Err(dmg("too many files"));
    }
    let mut files = Vec::new();
    for _ in 0..count {
        let nl = u32::from_le_bytes(take(4)?.try_into().unwrap()) as usize;
        let name = std::str::from_utf8(take(nl)?).map_err(|_| dmg("file name is not UTF-8"))?;
        check_name(name)?;
        let len = u64::from_le_bytes(take(8)?.try_into().unwrap());
        let len = usize::try_from(len).map_err(|_| dmg("file too large"))?;
        files.push((name, take(len)?));
    }
    if take(0).is_ok() && at != bytes.len() {
        return Err(dmg("trailing bytes"));
    }
    Ok(files)
}

/// Writes the files of an encoded bundle under `dir` straight from `bytes` (checked whole first, as
/// [`entries`] does), leaving what was written for the caller to remove on an error.
pub fn unpack_encoded(bytes: &[u8], dir: &Path) -> Result<(), BundleError> {
    for (name, data) in entries(bytes)? {
        write_entry(dir, name, data)?;
    }
    Ok(())
}

fn write_entry(dir: &Path, name: &str, data: &[u8]) -> Result<(), BundleError> {
    check_name(name)?;
    let p = dir.join(name);
    if let Some(parent) = p.parent() {
        std::fs::create_dir_all(parent).map_err(|source| BundleError::Io {
            path: parent.to_path_buf(),
            source,
        })?;
    }
    std::fs::write(&p, data).map_err(|source| BundleError::Io { path: p, source })
}

/// The JSON of a `.gltf` (the whole file) or a `.glb` (its first chunk).
fn gltf_json_chunk(bytes: &[u8]) -> Result<&[u8], String> {
    if bytes.starts_with(b"glTF") {
        if bytes.len() < 20 {
            return Err("truncated GLB header".into());
        }
        let len = u32::from_le_bytes(bytes[12..16].try_into().unwrap()) as usize;
        if &bytes[16..20] != b"JSON" || bytes.len() < 20 + len {
            return Err("GLB without a JSON chunk".into());
        }
        Ok(&bytes[20..20 + len])
    } else {
        Ok(bytes)
    }
}

/// `%XX` escapes decoded as the glTF importer does (invalid escapes are kept as written), by bytes so
/// that an escape cut short by a multi-byte character never splits it. The renderer's loader uses it too.
pub fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        let hex = |c: u8| (c as char).to_digit(16);
        if b[i] == b'%'
            && i + 2 < b.len()
            && let (Some(h), Some(l)) = (hex(b[i + 1]), hex(b[i + 2]))
        {
            out.push((h * 16 + l) as u8);
            i += 3;
            continue;
        }
        out.push(b[i]);
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_checked() {
        for ok in ["a.gltf", "tex/a b.png", "x/y/z.bin"] {
            check_name(ok).unwrap();
        }
        for bad in [
            "",
            "/etc/passwd",
            "../a",
            "a/../../b",
            "a//b",
            "./a",
            "a\\b",
            "c:\\x",
            "a/\u{0}",
        ] {
            assert!(check_name(bad).is_err(), "{bad:?} accepted");
        }
    }

    #[test]
    fn round_trip_and_damage() {
        let b = Bundle {
            files: vec![
                ("s.gltf".into(), b"{}".to_vec()),
                ("t/x.bin".into(), vec![1, 2, 3]),
            ],
        };
        let e = b.encode();
        assert_eq!(Bundle::decode(&e).unwrap(), b);
        for cut in [0, 7, 12, e.len() - 1] {
            assert!(Bundle::decode(&e[..cut]).is_err(), "cut at {cut}");
        }
        let mut longer = e.clone();
        longer.push(0);
        assert!(Bundle::decode(&longer).is_err());
        // A hostile name inside an otherwise valid bundle.
        let evil = Bundle {
            files: vec![("../evil".into(), vec![])],
        }
        .encode();
        assert!(matches!(
            Bundle::decode(&evil),
            Err(BundleError::BadName(_))
        ));
    }

    #[test]
    fn gltf_with_external_files() {
        let d = tempfile::tempdir().unwrap();
        std::fs::create_dir(d.path().join("tex")).unwrap();
        std::fs::write(d.path().join("m.bin"), [9u8; 4]).unwrap();
        std::fs::write(d.path().join("tex/a b.png"), [7u8; 2]).unwrap();
        let json = r#"{"asset":{"version":"2.0"},"buffers":[{"uri":"m.bin","byteLength":4},{"uri":"data:application/octet-stream;base64,AAAA","byteLength":3}],"images":[{"uri":"tex/a%20b.png"}]}"#;
        std::fs::write(d.path().join("s.gltf"), json).unwrap();
        let (b, entry) = Bundle::from_gltf(&d.path().join("s.gltf")).unwrap();
        assert_eq!(entry, "s.gltf");
        let names: Vec<_> = b.files.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["s.gltf", "m.bin", "tex/a b.png"]);
        let out = tempfile::tempdir().unwrap();
        b.unpack_into(out.path()).unwrap();
        assert_eq!(
            std::fs::read(out.path().join("tex/a b.png")).unwrap(),
            [7, 7]
        );

        let climbing = r#"{"asset":{"version":"2.0"},"images":[{"uri":"../x.png"}]}"#;
        std::fs::write(d.path().join("c.gltf"), climbing).unwrap();
        assert!(Bundle::from_gltf(&d.path().join("c.gltf")).is_err());
        let absolute = r#"{"asset":{"version":"2.0"},"images":[{"uri":"file:///etc/passwd"}]}"#;
        std::fs::write(d.path().join("f.gltf"), absolute).unwrap();
        assert!(Bundle::from_gltf(&d.path().join("f.gltf")).is_err());
    }
}
