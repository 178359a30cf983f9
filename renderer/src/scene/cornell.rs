//! `builtin:cornell`: the classic Cornell box, generated in code.
//!
//! Geometry is the measured data published by the Cornell Program of Computer Graphics ("Cornell Box
//! Data"), in metres; colours are the usual linear-sRGB integrations of the published spectra (as in
//! Mitsuba's cbox). The ceiling has a hole where the light is, so the light quad does not z-fight.
//! This is exactly `shared/reference/tool/make_cornell.py --animate`: the camera dollies from z = −0.8 to
//! −0.5 m and yaws by 10° over 2 s — 48 frames at 24 fps — so Mitsuba references of any frame can be
//! made with that tool.

use glam::{Quat, Vec3, Vec4};

use super::anim::{Animation, Channel, Interpolation, Local, Path};
use super::{Asset, Material, Node, Primitive, Projection};

const WHITE: [f32; 3] = [0.885809, 0.698859, 0.666422];
const RED: [f32; 3] = [0.570068, 0.0430135, 0.0443706];
const GREEN: [f32; 3] = [0.105421, 0.37798, 0.076425];
const RADIANCE: [f32; 3] = [18.387, 13.9873, 6.75357];

type Quad = [[f32; 3]; 4];

const Y_CEIL: f32 = 548.8;
const FLOOR: Quad = [
    [552.8, 0.0, 0.0],
    [0.0, 0.0, 0.0],
    [0.0, 0.0, 559.2],
    [549.6, 0.0, 559.2],
];
const BACK: Quad = [
    [549.6, 0.0, 559.2],
    [0.0, 0.0, 559.2],
    [0.0, 548.8, 559.2],
    [556.0, 548.8, 559.2],
];
const RIGHT_GREEN: Quad = [
    [0.0, 0.0, 559.2],
    [0.0, 0.0, 0.0],
    [0.0, 548.8, 0.0],
    [0.0, 548.8, 559.2],
];
const LEFT_RED: Quad = [
    [552.8, 0.0, 0.0],
    [549.6, 0.0, 559.2],
    [556.0, 548.8, 559.2],
    [556.0, 548.8, 0.0],
];
const LIGHT: Quad = [
    [343.0, 548.8, 227.0],
    [343.0, 548.8, 332.0],
    [213.0, 548.8, 332.0],
    [213.0, 548.8, 227.0],
];
/// The ceiling around the light's hole, as (x, z) corners.
const CEILING: [[[f32; 2]; 4]; 4] = [
    [[0.0, 0.0], [213.0, 0.0], [213.0, 559.2], [0.0, 559.2]],
    [[343.0, 0.0], [556.0, 0.0], [556.0, 559.2], [343.0, 559.2]],
    [[213.0, 0.0], [343.0, 0.0], [343.0, 227.0], [213.0, 227.0]],
    [
        [213.0, 332.0],
        [343.0, 332.0],
        [343.0, 559.2],
        [213.0, 559.2],
    ],
];
const SHORT_BLOCK: [Quad; 5] = [
    [
        [130.0, 165.0, 65.0],
        [82.0, 165.0, 225.0],
        [240.0, 165.0, 272.0],
        [290.0, 165.0, 114.0],
    ],
    [
        [290.0, 0.0, 114.0],
        [290.0, 165.0, 114.0],
        [240.0, 165.0, 272.0],
        [240.0, 0.0, 272.0],
    ],
    [
        [130.0, 0.0, 65.0],
        [130.0, 165.0, 65.0],
        [290.0, 165.0, 114.0],
        [290.0, 0.0, 114.0],
    ],
    [
        [82.0, 0.0, 225.0],
        [82.0, 165.0, 225.0],
        [130.0, 165.0, 65.0],
        [130.0, 0.0, 65.0],
    ],
    [
        [240.0, 0.0, 272.0],
        [240.0, 165.0, 272.0],
        [82.0, 165.0, 225.0],
        [82.0, 0.0, 225.0],
    ],
];
const TALL_BLOCK: [Quad; 5] = [
    [
        [423.0, 330.0, 247.0],
        [265.0, 330.0, 296.0],
        [314.0, 330.0, 456.0],
        [472.0, 330.0, 406.0],
    ],
    [
        [423.0, 0.0, 247.0],
        [423.0, 330.0, 247.0],
        [472.0, 330.0, 406.0],
        [472.0, 0.0, 406.0],
    ],
    [
        [472.0, 0.0, 406.0],
        [472.0, 330.0, 406.0],
        [314.0, 330.0, 456.0],
        [314.0, 0.0, 456.0],
    ],
    [
        [314.0, 0.0, 456.0],
        [314.0, 330.0, 456.0],
        [265.0, 330.0, 296.0],
        [265.0, 0.0, 296.0],
    ],
    [
        [265.0, 0.0, 296.0],
        [265.0, 330.0, 296.0],
        [423.0, 330.0, 247.0],
        [423.0, 0.0, 247.0],
    ],
];
const ROOM_CENTER: Vec3 = Vec3::new(278.0, 274.4, 279.6);

/// Orders the quad so that its counter-clockwise normal points along `want`.
fn orient(q: &Quad, want: Vec3) -> [Vec3; 4] {
    let mut v = q.map(Vec3::from);
    if (v[1] - v[0]).cross(v[2] - v[0]).dot(want) < 0.0 {
        v.reverse();
    }
    v
}

fn mean(q: &[Vec3]) -> Vec3 {
    q.iter().copied().sum::<Vec3>() / q.len() as f32
}

fn primitive(quads: &[[Vec3; 4]], material: u32) -> Primitive {
    let mut positions = Vec::new();
    let mut indices = Vec::new();
    for q in quads {
        let b = positions.len() as u32;
        positions.extend(q.iter().map(|&p| p * 0.001));
        indices.push([b, b + 1, b + 2]);
        indices.push([b, b + 2, b + 3]);
    }
    Primitive {
        positions,
        normals: None,
        uvs: None,
        indices,
        material,
        skin: None,
        targets: Vec::new(),
    }
}

fn lambert(name: &str, rgb: [f32; 3]) -> Material {
    Material {
        name: name.into(),
        base_color: [rgb[0], rgb[1], rgb[2], 1.0],
        ..Material::default()
    }
}

pub(crate) fn asset() -> Asset {
    let mut walls = vec![
        orient(&FLOOR, ROOM_CENTER - mean(&FLOOR.map(Vec3::from))),
        orient(&BACK, ROOM_CENTER - mean(&BACK.map(Vec3::from))),
    ];
    for c in &CEILING {
        walls.push(orient(&c.map(|[x, z]| [x, Y_CEIL, z]), -Vec3::Y));
    }
    let block = |faces: &[Quad; 5]| {
        let all: Vec<Vec3> = faces.iter().flat_map(|f| f.map(Vec3::from)).collect();
        let centre = mean(&all);
        faces
            .iter()
            .map(|f| orient(f, mean(&f.map(Vec3::from)) - centre))
            .collect::<Vec<_>>()
    };
    let meshes = vec![
        vec![primitive(&walls, 0)],
        vec![primitive(
            &[orient(
                &LEFT_RED,
                ROOM_CENTER - mean(&LEFT_RED.map(Vec3::from)),
            )],
            1,
        )],
        vec![primitive(
            &[orient(
                &RIGHT_GREEN,
                ROOM_CENTER - mean(&RIGHT_GREEN.map(Vec3::from)),
            )],
            2,
        )],
        vec![primitive(&block(&SHORT_BLOCK), 0)],
        vec![primitive(&block(&TALL_BLOCK), 0)],
        vec![primitive(&[orient(&LIGHT, -Vec3::Y)], 3)],
    ];
    let mut light = lambert("light", WHITE);
    light.emissive = RADIANCE;
    let materials = vec![
        lambert("white", WHITE),
        lambert("red", RED),
        lambert("green", GREEN),
        light,
    ];

    let mut nodes: Vec<Node> = (0..meshes.len())
        .map(|m| Node {
            local: Local::Trs {
                t: Vec3::ZERO,
                r: Quat::IDENTITY,
                s: Vec3::ONE,
            },
            children: vec![],
            mesh: Some(m),
            camera: None,
            light: None,
            skin: None,
            weights: None,
        })
        .collect();
    let camera = nodes.len();
    nodes.push(Node {
        local: Local::Trs {
            t: Vec3::new(0.278, 0.273, -0.8),
            r: Quat::from_xyzw(0.0, 1.0, 0.0, 0.0),
            s: Vec3::ONE,
        },
        children: vec![],
        mesh: None,
        camera: Some(Projection::Perspective {
            yfov: 2.0 * (12.5f32 / 35.0).atan(),
        }),
        light: None,
        skin: None,
        weights: None,
    });
    let times = vec![0.0, 1.0, 2.0];
    let yaw = |deg: f32| Vec4::from(Quat::from_rotation_y((180.0 + deg).to_radians()));
    let channels = vec![
        Channel {
            node: camera,
            path: Path::Translation,
            interpolation: Interpolation::Linear,
            times: times.clone(),
            values: [-0.8, -0.65, -0.5]
                .map(|z| Vec4::new(0.278, 0.273, z, 0.0))
                .to_vec(),
        },
        Channel {
            node: camera,
            path: Path::Rotation,
            interpolation: Interpolation::Linear,
            times,
            values: vec![yaw(0.0), yaw(5.0), yaw(10.0)],
        },
    ];
    Asset {
        path: "builtin:cornell".into(),
        roots: (0..nodes.len()).collect(),
        nodes,
        meshes,
        materials,
        animations: vec![Animation {
            name: Some("camera dolly".into()),
            channels,
            weights: Vec::new(),
        }],
        ..Asset::default()
    }
}
