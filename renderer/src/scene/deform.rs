//! Deformed meshes: glTF morph targets and linear blend skinning, evaluated on the CPU at a frame's
//! time.
//!
//! A deformed node's geometry at time t is a pure function of t and the file — never of the frame
//! range a worker built — so a sample that hits it is the same whoever renders it. The order is the
//! spec's: each morph target's displacements, times its weight, are added to the base shape; then each
//! vertex moves by the blend of its joints' matrices (joint world × inverse bind matrix), which puts it
//! in world space (the skinned mesh node's own transform is ignored, as glTF says). Normals take the
//! same steps: target normal displacements, then the blend's inverse transpose.

use glam::{Mat3, Mat4, Vec3};

/// A glTF skin: its joint nodes and their inverse bind matrices (identity where the file gives none,
/// as the spec says).
#[derive(Clone, Debug)]
pub(crate) struct Skin {
    pub joints: Vec<usize>,
    pub inverse_bind: Vec<Mat4>,
}

/// A primitive's JOINTS_0 / WEIGHTS_0, the weights normalised to sum to 1 at load.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct SkinWeights {
    pub joints: Vec<[u16; 4]>,
    pub weights: Vec<[f32; 4]>,
}

/// One morph target of a primitive: displacements of POSITION and NORMAL (either may be absent).
#[derive(Clone, Debug, Default, PartialEq)]
pub(crate) struct MorphTarget {
    pub positions: Option<Vec<Vec3>>,
    pub normals: Option<Vec<Vec3>>,
}

/// Scales `w` to sum to 1 (the spec: weights MUST sum to 1; files that miss it by rounding or by
/// quantisation are read as the proportions they give). `None` when they cannot be: a negative or
/// non-finite weight, or all zero.
pub(crate) fn normalised(w: [f32; 4]) -> Option<[f32; 4]> {
    if w.iter().any(|x| !x.is_finite() || *x < 0.0) {
        return None;
    }
    let sum: f32 = w.iter().sum();
    (sum > 0.0).then(|| w.map(|x| x / sum))
}

/// `base` plus each target's displacement times its weight (targets without this attribute add
/// nothing). Targets past the end of `weights` weigh 0.
pub(crate) fn morphed<'a>(
    base: &[Vec3],
    targets: impl Iterator<Item = Option<&'a [Vec3]>>,
    weights: &[f32],
) -> Vec<Vec3> {
    let mut out = base.to_vec();
    for (d, &w) in targets.zip(weights) {
        if let Some(d) = d
            && w != 0.0
        {
            for (o, &v) in out.iter_mut().zip(d) {
                *o += w * v;
            }
        }
    }
    out
}

/// Per joint of `skin`: world × inverse bind, the matrix that takes a bind-pose vertex to where the
/// joint has moved it.
pub(crate) fn joint_matrices(skin: &Skin, world: &[Mat4]) -> Vec<Mat4> {
    skin.joints
        .iter()
        .zip(&skin.inverse_bind)
        .map(|(&j, &ibm)| world[j] * ibm)
        .collect()
}

/// Positions (and normals, when given) moved by the blend of their joints' matrices.
pub(crate) fn skinned(
    positions: &[Vec3],
    normals: Option<&[Vec3]>,
    sw: &SkinWeights,
    joints: &[Mat4],
) -> (Vec<Vec3>, Option<Vec<Vec3>>) {
    let blend = |i: usize| -> Mat4 {
        let (j, w) = (sw.joints[i], sw.weights[i]);
        let mut m = Mat4::ZERO;
        for k in 0..4 {
            if w[k] != 0.0 {
                m += joints[j[k] as usize] * w[k];
            }
        }
        m
    };
    let mut p = Vec::with_capacity(positions.len());
    let mut n = normals.map(|_| Vec::with_capacity(positions.len()));
    for (i, &v) in positions.iter().enumerate() {
        let m = blend(i);
        p.push(m.transform_point3(v));
        if let (Some(out), Some(ns)) = (n.as_mut(), normals) {
            let nm = Mat3::from_mat4(m).inverse().transpose();
            let w = nm * ns[i];
            out.push(if w.is_finite() { w } else { Vec3::ZERO });
        }
    }
    (p, n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Quat;

    #[test]
    fn weights_normalise_and_bad_ones_are_refused() {
        assert_eq!(normalised([2.0, 2.0, 0.0, 0.0]), Some([0.5, 0.5, 0.0, 0.0]));
        assert_eq!(normalised([0.25, 0.25, 0.25, 0.25]), Some([0.25; 4]));
        assert_eq!(normalised([0.0; 4]), None);
        assert_eq!(normalised([1.0, -0.5, 0.0, 0.0]), None);
        assert_eq!(normalised([f32::NAN, 1.0, 0.0, 0.0]), None);
    }

    #[test]
    fn a_morph_target_at_weights_zero_half_and_one() {
        let base = [Vec3::ZERO, Vec3::X];
        let d = [Vec3::Y * 2.0, Vec3::Z * -4.0];
        let at = |w: f32| morphed(&base, std::iter::once(Some(&d[..])), &[w]);
        assert_eq!(at(0.0), base.to_vec());
        assert_eq!(at(0.5), vec![Vec3::Y, Vec3::new(1.0, 0.0, -2.0)]);
        assert_eq!(at(1.0), vec![Vec3::Y * 2.0, Vec3::new(1.0, 0.0, -4.0)]);
        // Two targets add; a target without this attribute adds nothing.
        let e = [Vec3::X, Vec3::X];
        let two = morphed(
            &base,
            [Some(&d[..]), None, Some(&e[..])].into_iter(),
            &[1.0, 9.0, 0.5],
        );
        assert_eq!(
            two,
            vec![Vec3::new(0.5, 2.0, 0.0), Vec3::new(1.5, 0.0, -4.0)]
        );
    }

    /// A strip along x from 0 to 2, joint 0 at the origin and joint 1 at x = 1; joint 1 turns 90°
    /// about z. Worked by hand: a vertex on joint 1 alone at (2, 0, 0) goes to (1, 1, 0); one half on
    /// each at (1, 0.5, 0) goes halfway between where each joint alone takes it.
    #[test]
    fn a_two_joint_strip_by_hand() {
        let world = [
            Mat4::IDENTITY,
            Mat4::from_translation(Vec3::X)
                * Mat4::from_quat(Quat::from_rotation_z(90f32.to_radians())),
        ];
        let skin = Skin {
            joints: vec![0, 1],
            // Bind pose: joint 1 at x = 1, unrotated.
            inverse_bind: vec![Mat4::IDENTITY, Mat4::from_translation(-Vec3::X)],
        };
        let mats = joint_matrices(&skin, &world);
        let positions = [
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(2.0, 0.0, 0.0),
            Vec3::new(1.0, 0.5, 0.0),
        ];
        let normals = [Vec3::Y, Vec3::Y, Vec3::Y];
        let sw = SkinWeights {
            joints: vec![[0, 0, 0, 0], [1, 0, 0, 0], [0, 1, 0, 0]],
            weights: vec![
                [1.0, 0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0, 0.0],
                [0.5, 0.5, 0.0, 0.0],
            ],
        };
        let (p, n) = skinned(&positions, Some(&normals), &sw, &mats);
        let close = |a: Vec3, b: Vec3| (a - b).length() < 1e-6;
        assert!(close(p[0], Vec3::ZERO), "{:?}", p[0]);
        assert!(close(p[1], Vec3::new(1.0, 1.0, 0.0)), "{:?}", p[1]);
        // Joint 0 leaves (1, 0.5) where it is; joint 1 takes it to (1 − 0.5, 0, 0) = (0.5, 0, 0).
        assert!(close(p[2], Vec3::new(0.75, 0.25, 0.0)), "{:?}", p[2]);
        let n = n.unwrap();
        assert!(close(n[0], Vec3::Y));
        // Joint 1 turns +y to −x.
        assert!(close(n[1].normalize(), -Vec3::X), "{:?}", n[1]);
    }

    #[test]
    fn a_translated_skeleton_carries_its_vertices() {
        // The whole skeleton translated by (0, 3, 0): every vertex follows (the mesh node's transform
        // is not an input at all; tests/deform.rs checks that a node's own offset is ignored).
        let world = [Mat4::from_translation(Vec3::Y * 3.0)];
        let skin = Skin {
            joints: vec![0],
            inverse_bind: vec![Mat4::IDENTITY],
        };
        let sw = SkinWeights {
            joints: vec![[0; 4]],
            weights: vec![[1.0, 0.0, 0.0, 0.0]],
        };
        let (p, _) = skinned(&[Vec3::X], None, &sw, &joint_matrices(&skin, &world));
        assert_eq!(p, vec![Vec3::new(1.0, 3.0, 0.0)]);
    }
}
