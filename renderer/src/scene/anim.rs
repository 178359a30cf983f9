//! Node TRS animation: LINEAR (slerp on the shortest path for rotations), STEP and CUBICSPLINE samplers,
//! clamped outside the key range, a later channel overriding an earlier one on the same node and path;
//! and morph target weights, interpolated the same way (component by component).

use glam::{Mat4, Quat, Vec3, Vec4};

/// A node's local transform as the file gives it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Local {
    Matrix(Mat4),
    Trs { t: Vec3, r: Quat, s: Vec3 },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Path {
    Translation,
    Rotation,
    Scale,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Interpolation {
    Linear,
    Step,
    CubicSpline,
}

/// One animation channel: key times and values (3 or 4 components; ×3 per key for CUBICSPLINE:
/// in-tangent, value, out-tangent).
#[derive(Clone, Debug)]
pub(crate) struct Channel {
    pub node: usize,
    pub path: Path,
    pub interpolation: Interpolation,
    pub times: Vec<f32>,
    pub values: Vec<Vec4>,
}

impl Channel {
    /// The channel's value at time `t` (seconds).
    pub fn sample(&self, t: f32) -> Vec4 {
        let k = self.times.len();
        let cubic = self.interpolation == Interpolation::CubicSpline;
        let value = |i: usize| {
            if cubic {
                self.values[3 * i + 1]
            } else {
                self.values[i]
            }
        };
        let out = if k == 1 || t <= self.times[0] {
            value(0)
        } else if t >= self.times[k - 1] {
            value(k - 1)
        } else {
            let j = self.times.partition_point(|&x| x <= t) - 1;
            let (t0, t1) = (self.times[j], self.times[j + 1]);
            let dt = t1 - t0;
            let u = if dt > 0.0 { (t - t0) / dt } else { 0.0 };
            match self.interpolation {
                Interpolation::Step => value(j),
                Interpolation::Linear if self.path == Path::Rotation => {
                    let a = Quat::from_vec4(value(j)).normalize();
                    let b = Quat::from_vec4(value(j + 1)).normalize();
                    Vec4::from(slerp_shortest(a, b, u))
                }
                Interpolation::Linear => value(j).lerp(value(j + 1), u),
                Interpolation::CubicSpline => {
                    let (u2, u3) = (u * u, u * u * u);
                    let out_tangent = self.values[3 * j + 2];
                    let in_tangent = self.values[3 * (j + 1)];
                    value(j) * (2.0 * u3 - 3.0 * u2 + 1.0)
                        + out_tangent * (dt * (u3 - 2.0 * u2 + u))
                        + value(j + 1) * (-2.0 * u3 + 3.0 * u2)
                        + in_tangent * (dt * (u3 - u2))
                }
            }
        };
        if self.path == Path::Rotation {
            Vec4::from(Quat::from_vec4(out).normalize())
        } else {
            out
        }
    }
}

/// A glTF animation as the file names it: its node channels and its morph weight channels.
#[derive(Clone, Debug, Default)]
pub(crate) struct Animation {
    pub name: Option<String>,
    pub channels: Vec<Channel>,
    pub weights: Vec<WeightChannel>,
}

/// One `weights` channel: per key, one value per morph target (×3 for CUBICSPLINE: in-tangents,
/// values, out-tangents, each `targets` long).
#[derive(Clone, Debug)]
pub(crate) struct WeightChannel {
    pub node: usize,
    pub interpolation: Interpolation,
    pub times: Vec<f32>,
    pub targets: usize,
    pub values: Vec<f32>,
}

impl WeightChannel {
    /// The weights at time `t` (seconds).
    pub fn sample(&self, t: f32) -> Vec<f32> {
        let (k, n) = (self.times.len(), self.targets);
        let cubic = self.interpolation == Interpolation::CubicSpline;
        let block = |i: usize, part: usize| -> &[f32] {
            let start = if cubic { (3 * i + part) * n } else { i * n };
            &self.values[start..start + n]
        };
        let value = |i: usize| block(i, 1).to_vec();
        if k == 1 || t <= self.times[0] {
            return value(0);
        }
        if t >= self.times[k - 1] {
            return value(k - 1);
        }
        let j = self.times.partition_point(|&x| x <= t) - 1;
        let (t0, t1) = (self.times[j], self.times[j + 1]);
        let dt = t1 - t0;
        let u = if dt > 0.0 { (t - t0) / dt } else { 0.0 };
        match self.interpolation {
            Interpolation::Step => value(j),
            Interpolation::Linear => {
                let (a, b) = (block(j, 1), block(j + 1, 1));
                a.iter().zip(b).map(|(a, b)| a + (b - a) * u).collect()
            }
            Interpolation::CubicSpline => {
                let (u2, u3) = (u * u, u * u * u);
                let (p0, m0) = (block(j, 1), block(j, 2));
                let (p1, m1) = (block(j + 1, 1), block(j + 1, 0));
                (0..n)
                    .map(|c| {
                        p0[c] * (2.0 * u3 - 3.0 * u2 + 1.0)
                            + m0[c] * (dt * (u3 - 2.0 * u2 + u))
                            + p1[c] * (-2.0 * u3 + 3.0 * u2)
                            + m1[c] * (dt * (u3 - u2))
                    })
                    .collect()
            }
        }
    }
}

/// glTF's slerp: shortest path, and a normalised lerp when the quaternions nearly coincide.
fn slerp_shortest(a: Quat, mut b: Quat, u: f32) -> Quat {
    let mut d = a.dot(b);
    if d < 0.0 {
        b = -b;
        d = -d;
    }
    if d > 0.9995 {
        return Quat::from_vec4(Vec4::from(a).lerp(Vec4::from(b), u)).normalize();
    }
    let th = d.min(1.0).acos();
    let s = th.sin();
    Quat::from_vec4(
        Vec4::from(a) * (((1.0 - u) * th).sin() / s) + Vec4::from(b) * ((u * th).sin() / s),
    )
}

/// Local matrices of every node at time `t`.
pub(crate) fn evaluate(nodes: &[super::Node], channels: &[Channel], t: f32) -> Vec<Mat4> {
    let mut trs: Vec<Option<(Vec3, Quat, Vec3)>> = nodes
        .iter()
        .map(|n| match n.local {
            Local::Trs { t, r, s } => Some((t, r, s)),
            Local::Matrix(_) => None,
        })
        .collect();
    for c in channels {
        // An animated node with a matrix starts from its decomposition (glTF forbids the combination,
        // but the decomposition is the only sensible reading).
        let entry = trs[c.node].get_or_insert_with(|| match nodes[c.node].local {
            Local::Matrix(m) => {
                let (s, r, t) = m.to_scale_rotation_translation();
                (t, r, s)
            }
            Local::Trs { t, r, s } => (t, r, s),
        });
        let v = c.sample(t);
        match c.path {
            Path::Translation => entry.0 = v.truncate(),
            Path::Rotation => entry.1 = Quat::from_vec4(v),
            Path::Scale => entry.2 = v.truncate(),
        }
    }
    nodes
        .iter()
        .zip(trs)
        .map(|(n, trs)| match (trs, n.local) {
            (Some((t, r, s)), _) => Mat4::from_scale_rotation_translation(s, r, t),
            (None, Local::Matrix(m)) => m,
            (None, Local::Trs { .. }) => unreachable!("TRS nodes always have an entry"),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn channel(
        path: Path,
        interpolation: Interpolation,
        times: &[f32],
        values: &[Vec4],
    ) -> Channel {
        Channel {
            node: 0,
            path,
            interpolation,
            times: times.to_vec(),
            values: values.to_vec(),
        }
    }

    #[test]
    fn linear_step_and_clamping() {
        let c = channel(
            Path::Translation,
            Interpolation::Linear,
            &[1.0, 3.0],
            &[Vec4::ZERO, Vec4::splat(2.0)],
        );
        assert_eq!(c.sample(0.0), Vec4::ZERO);
        assert_eq!(c.sample(2.0), Vec4::ONE);
        assert_eq!(c.sample(5.0), Vec4::splat(2.0));
        let s = Channel {
            interpolation: Interpolation::Step,
            ..c
        };
        assert_eq!(s.sample(2.9), Vec4::ZERO);
    }

    #[test]
    fn slerp_takes_the_short_way() {
        let a = Quat::IDENTITY;
        let b = -Quat::from_rotation_y(0.5); // the same rotation, other hemisphere
        let c = channel(
            Path::Rotation,
            Interpolation::Linear,
            &[0.0, 1.0],
            &[a.into(), b.into()],
        );
        let mid = Quat::from_vec4(c.sample(0.5));
        assert!(mid.angle_between(Quat::from_rotation_y(0.25)) < 1e-5);
    }

    #[test]
    fn weights_interpolate_per_target() {
        let c = WeightChannel {
            node: 0,
            interpolation: Interpolation::Linear,
            times: vec![0.0, 2.0],
            targets: 2,
            values: vec![0.0, 1.0, 1.0, 0.0],
        };
        assert_eq!(c.sample(-1.0), vec![0.0, 1.0]);
        assert_eq!(c.sample(1.0), vec![0.5, 0.5]);
        assert_eq!(c.sample(3.0), vec![1.0, 0.0]);
        let s = WeightChannel {
            interpolation: Interpolation::Step,
            ..c.clone()
        };
        assert_eq!(s.sample(1.9), vec![0.0, 1.0]);
        // CUBICSPLINE: [in, value, out] per key; zero tangents give a smoothstep per target.
        let k = WeightChannel {
            interpolation: Interpolation::CubicSpline,
            values: vec![9.0, 9.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 9.0, 9.0],
            ..c
        };
        assert_eq!(k.sample(0.0), vec![0.0, 1.0]);
        assert_eq!(k.sample(2.0), vec![1.0, 0.0]);
        let mid = k.sample(1.0);
        assert!((mid[0] - 0.5).abs() < 1e-6 && (mid[1] - 0.5).abs() < 1e-6);
    }

    #[test]
    fn cubic_spline_hits_keys_and_follows_tangents() {
        // Keys 0 → 1 over [0, 1] with zero tangents: smoothstep.
        let v = [
            Vec4::ZERO,
            Vec4::ZERO,
            Vec4::ZERO,
            Vec4::ZERO,
            Vec4::ONE,
            Vec4::ZERO,
        ];
        let c = channel(
            Path::Translation,
            Interpolation::CubicSpline,
            &[0.0, 1.0],
            &v,
        );
        assert_eq!(c.sample(1.0), Vec4::ONE);
        assert!((c.sample(0.25).x - (3.0 * 0.0625 - 2.0 * 0.015625)).abs() < 1e-6);
    }
}
