//! Pinhole and orthographic cameras with the reference conventions: local −Z is the view direction, +Y
//! up, `yfov` vertical, aspect W/H, scale and shear removed from the node's world matrix.

use glam::{Mat4, Vec3, Vec4};
pub use gridlight_proto::settings::{CameraKey, DEFAULT_YFOV_DEG};

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Projection {
    /// Vertical field of view in radians.
    Perspective { yfov: f32 },
    /// Half-height of the view volume; the half-width is `ymag × W/H` (glTF `xmag` is ignored).
    Orthographic { ymag: f32 },
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// Rigid world-from-camera matrix.
    pub world: Mat4,
    pub projection: Projection,
}

/// A camera placed by eye and target.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LookAt {
    pub eye: Vec3,
    pub target: Vec3,
    pub up: Vec3,
    /// Degrees.
    pub yfov: f32,
}

impl LookAt {
    pub fn camera(&self) -> Result<Camera, String> {
        let f = self.target - self.eye;
        let r = f.cross(self.up);
        if f.length_squared() == 0.0
            || r.length_squared() <= 1e-12 * f.length_squared() * self.up.length_squared()
        {
            return Err(format!(
                "camera eye {:?}, target {:?} and up {:?} do not define a view (coincident or parallel)",
                self.eye, self.target, self.up
            ));
        }
        if !(self.yfov > 0.0 && self.yfov < 180.0) {
            return Err(format!(
                "yfov {} must be between 0 and 180 degrees",
                self.yfov
            ));
        }
        let f = f.normalize();
        let r = r.normalize();
        let u = r.cross(f);
        Ok(Camera {
            world: Mat4::from_cols(
                r.extend(0.0),
                u.extend(0.0),
                (-f).extend(0.0),
                self.eye.extend(1.0),
            ),
            projection: Projection::Perspective {
                yfov: self.yfov.to_radians(),
            },
        })
    }
}

/// A camera given on the command line instead of the file's.
#[derive(Clone, Debug, PartialEq, Default)]
pub enum CameraOverride {
    #[default]
    None,
    LookAt(LookAt),
    /// Key (eye, target) pairs visited in order over the frame range, linearly interpolated (the paper's
    /// A→B walk through a scene with no animated camera).
    Path {
        keys: Vec<(Vec3, Vec3)>,
        up: Vec3,
        yfov: f32,
    },
}

impl CameraOverride {
    /// The override's camera at frame index `i` of `count`, or `None` when there is no override.
    pub fn camera_at(&self, i: u32, count: u32) -> Result<Option<Camera>, String> {
        match self {
            CameraOverride::None => Ok(None),
            CameraOverride::LookAt(l) => l.camera().map(Some),
            CameraOverride::Path { keys, up, yfov } => {
                if keys.is_empty() {
                    return Err("camera path has no points".into());
                }
                let s = if count > 1 {
                    i as f32 / (count - 1) as f32
                } else {
                    0.0
                };
                let x = s * (keys.len() - 1) as f32;
                let j = (x.floor() as usize).min(keys.len() - 1);
                let u = x - j as f32;
                let (e0, t0) = keys[j];
                let (e1, t1) = keys[(j + 1).min(keys.len() - 1)];
                LookAt {
                    eye: e0.lerp(e1, u),
                    target: t0.lerp(t1, u),
                    up: *up,
                    yfov: *yfov,
                }
                .camera()
                .map(Some)
            }
        }
    }

    /// A camera path over the frames; no keys: no override (the scene's own camera).
    pub fn path(keys: &[CameraKey], up: Vec3, yfov: f32) -> Self {
        if keys.is_empty() {
            return CameraOverride::None;
        }
        CameraOverride::Path {
            keys: keys
                .iter()
                .map(|k| (Vec3::from(k.eye), Vec3::from(k.target)))
                .collect(),
            up,
            yfov,
        }
    }
}

/// Removes scale and shear (Gram–Schmidt keeping −Z and +Y), as the references do.
pub(crate) fn rigid_part(m: Mat4) -> Mat4 {
    let z = m.z_axis.truncate().normalize_or(Vec3::Z);
    let y0 = m.y_axis.truncate();
    let y = (y0 - y0.dot(z) * z).normalize_or(z.any_orthonormal_vector());
    let x = y.cross(z);
    Mat4::from_cols(
        x.extend(0.0),
        y.extend(0.0),
        z.extend(0.0),
        Vec4::from((m.w_axis.truncate(), 1.0)),
    )
}

/// Looks along −Z at the centre of the bounds from far enough that the bounding sphere fits the default
/// vertical field of view.
pub(crate) fn auto_camera(lo: Vec3, hi: Vec3) -> Camera {
    let c = (lo + hi) * 0.5;
    let r = ((hi - lo).length() * 0.5).max(1e-3);
    let d = r / (DEFAULT_YFOV_DEG.to_radians() * 0.5).sin();
    LookAt {
        eye: c + Vec3::new(0.0, 0.0, d),
        target: c,
        up: Vec3::Y,
        yfov: DEFAULT_YFOV_DEG,
    }
    .camera()
    .expect("axis-aligned view is well defined")
}
