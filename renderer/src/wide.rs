//! Wide (4-ary) bottom-level trees with 8-bit child boxes, collapsed from the binary SAH trees of
//! `bvh.rs` (after Ylitie, Karras & Laine 2017, "Efficient incoherent ray traversal on GPUs through
//! compressed wide BVHs", four children instead of eight). A node is four vec4s — one load each on
//! lavapipe, which pays per load per lane — holding the children's boxes quantized to 8 bits a plane on
//! a power-of-two grid over the node's box (planes moved outward, so a decoded box always holds the
//! exact one), their kinds and their indices: a traversal step tests four boxes from the loads a binary
//! node spent on two.
//!
//! Depth: every wide node takes two binary levels, so a binary tree `bvh::BLAS_STACK` deep gives a
//! wide one at most [`MAX_DEPTH`] deep, and a traversal that pushes at most three children per node
//! needs at most [`STACK`] entries (`WIDE_STACK` in `traverse_bvh.wgsl`, checked by naga).

use crate::bvh::Aabb;
use crate::layout::GpuBvhNode;
pub use crate::layout::GpuWideNode;
use glam::Vec3;

/// Wide levels of a bottom-level tree (half the binary builder's bound).
pub const MAX_DEPTH: usize = crate::bvh::BLAS_STACK.div_ceil(2);
/// Entries of the wide traversal's stack: three pushes per level.
pub const STACK: usize = 3 * MAX_DEPTH;

/// Kind of a child (16 bits of `GpuWideNode::c`): none.
pub const EMPTY: u32 = 0;
/// Kind of a child: an inner node. Any other kind is a leaf of that many triangles (1 ..= 0xfffe).
pub const INNER: u32 = 0xffff;

#[derive(Clone, Copy)]
struct Child {
    bounds: Aabb,
    index: u32,
    meta: u32,
}

fn sides(n: &GpuBvhNode) -> [(Aabb, u32, u32); 2] {
    [
        (
            Aabb {
                lo: n.a_lo.into(),
                hi: n.a_hi.into(),
            },
            n.a_child,
            n.a_count,
        ),
        (
            Aabb {
                lo: n.b_lo.into(),
                hi: n.b_hi.into(),
            },
            n.b_child,
            n.b_count,
        ),
    ]
}

/// The decoded plane origin + q·2^e, computed as the kernels compute it.
fn decode(origin: f32, q: u32, e: i32) -> f32 {
    origin + q as f32 * (e as f32).exp2()
}

/// Collapses a binary tree (root at 0, child indices local) into a wide one (root at 0).
pub fn collapse(bin: &[GpuBvhNode]) -> Vec<GpuWideNode> {
    let mut out: Vec<GpuWideNode> = Vec::new();
    // (binary node, wide slot)
    let mut todo = vec![(0u32, 0usize)];
    out.push(bytemuck::Zeroable::zeroed());
    while let Some((b, slot)) = todo.pop() {
        let n = &bin[b as usize];
        let mut kids: Vec<Child> = Vec::with_capacity(4);
        let s = sides(n);
        // A one-leaf tree repeats its leaf as both children: keep it once.
        let same = n.a_count > 0 && n.a_child == n.b_child && n.a_count == n.b_count;
        for (i, (bounds, child, count)) in s.into_iter().enumerate() {
            if same && i == 1 {
                continue;
            }
            if count > 0 {
                kids.push(Child {
                    bounds,
                    index: child,
                    meta: count,
                });
            } else {
                for (gb, gc, gn) in sides(&bin[child as usize]) {
                    if gn > 0 {
                        kids.push(Child {
                            bounds: gb,
                            index: gc,
                            meta: gn,
                        });
                    } else {
                        kids.push(Child {
                            bounds: gb,
                            index: gc,
                            meta: INNER,
                        });
                    }
                }
            }
        }
        let mut node = quantize(&kids);
        for (k, c) in kids.iter().enumerate() {
            if c.meta == INNER {
                let w = out.len();
                out.push(bytemuck::Zeroable::zeroed());
                node.d[k] = w as u32;
                todo.push((c.index, w));
            }
        }
        out[slot] = node;
    }
    out
}

fn quantize(kids: &[Child]) -> GpuWideNode {
    assert!(kids.len() <= 4 && !kids.is_empty());
    let mut all = Aabb::EMPTY;
    for k in kids {
        assert!(
            k.meta == INNER || (k.meta != EMPTY && k.meta < INNER),
            "a leaf of {} triangles does not fit a wide node",
            k.meta
        );
        all.grow(&k.bounds);
    }
    let origin = all.lo;
    let mut exps = [0i32; 3];
    let mut lo = [[255u32; 4]; 3];
    let mut hi = [[0u32; 4]; 3];
    for axis in 0..3 {
        let ext = all.hi[axis] - origin[axis];
        let mut e = if ext > 0.0 {
            (ext / 255.0).log2().ceil() as i32
        } else {
            -126
        };
        e = e.clamp(-126, 127);
        'grow: loop {
            for (k, c) in kids.iter().enumerate() {
                let (l, h) = (c.bounds.lo[axis], c.bounds.hi[axis]);
                let s = (e as f32).exp2();
                let mut ql = (((l - origin[axis]) / s).floor().max(0.0) as u32).min(255);
                while ql > 0 && decode(origin[axis], ql, e) > l {
                    ql -= 1;
                }
                let mut qh = (((h - origin[axis]) / s).ceil().max(0.0) as u32).min(255);
                while qh < 255 && decode(origin[axis], qh, e) < h {
                    qh += 1;
                }
                if decode(origin[axis], qh, e) < h || decode(origin[axis], ql, e) > l {
                    e += 1;
                    continue 'grow;
                }
                lo[axis][k] = ql;
                hi[axis][k] = qh;
            }
            break;
        }
        // 2^127 steps of 255 would be boxes beyond f32's range: scenes are checked finite on load.
        assert!(e <= 127, "a node {ext} wide cannot be quantized");
        exps[axis] = e;
    }
    let pack = |v: [u32; 4]| v[0] | v[1] << 8 | v[2] << 16 | v[3] << 24;
    let mut meta = [EMPTY; 4];
    let mut d = [0u32; 4];
    for (k, c) in kids.iter().enumerate() {
        meta[k] = c.meta;
        d[k] = c.index;
    }
    let biased = |e: i32| (e + 127) as u32;
    GpuWideNode {
        a: [
            origin.x.to_bits(),
            origin.y.to_bits(),
            origin.z.to_bits(),
            biased(exps[0]) | biased(exps[1]) << 8 | biased(exps[2]) << 16,
        ],
        b: [pack(lo[0]), pack(lo[1]), pack(lo[2]), pack(hi[0])],
        c: [
            pack(hi[1]),
            pack(hi[2]),
            meta[0] | meta[1] << 16,
            meta[2] | meta[3] << 16,
        ],
        d,
    }
}

/// The box of child `k` as the kernels decode it (for tests).
pub fn decoded(n: &GpuWideNode, k: usize) -> Aabb {
    let origin = Vec3::new(
        f32::from_bits(n.a[0]),
        f32::from_bits(n.a[1]),
        f32::from_bits(n.a[2]),
    );
    let e = |a: usize| ((n.a[3] >> (8 * a)) & 0xff) as i32 - 127;
    let byte = |w: u32| (w >> (8 * k)) & 0xff;
    let q_lo = [byte(n.b[0]), byte(n.b[1]), byte(n.b[2])];
    let q_hi = [byte(n.b[3]), byte(n.c[0]), byte(n.c[1])];
    Aabb {
        lo: Vec3::from_array(std::array::from_fn(|a| decode(origin[a], q_lo[a], e(a)))),
        hi: Vec3::from_array(std::array::from_fn(|a| decode(origin[a], q_hi[a], e(a)))),
    }
}

/// The kind of child `k` (`EMPTY`, `INNER`, else a leaf's triangle count).
pub fn kind(n: &GpuWideNode, k: usize) -> u32 {
    (n.c[2 + k / 2] >> (16 * (k % 2))) & 0xffff
}

/// Wide nodes on the longest root-to-leaf path.
pub fn depth_of(nodes: &[GpuWideNode]) -> usize {
    let mut max = 0;
    let mut stack = vec![(0u32, 1usize)];
    while let Some((i, d)) = stack.pop() {
        max = max.max(d);
        let n = &nodes[i as usize];
        for k in 0..4 {
            if kind(n, k) == INNER {
                stack.push((n.d[k], d + 1));
            }
        }
    }
    max
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bvh;

    struct Lcg(u64);
    impl Lcg {
        fn f(&mut self) -> f32 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (self.0 >> 40) as f32 / (1u64 << 24) as f32
        }
    }

    fn contains(outer: &Aabb, inner: &Aabb) -> bool {
        (0..3).all(|a| outer.lo[a] <= inner.lo[a] && outer.hi[a] >= inner.hi[a])
    }

    /// Random child boxes at every scale the scenes have (10⁻⁶ to 10⁶ from the origin, extents from 0
    /// to 10⁴): each decoded box holds the exact one; each plane is at most two grid steps (plus the
    /// rounding of the origin's magnitude) outside it, and the grid is no coarser than twice the
    /// finest one whose 255 steps span the node.
    #[test]
    fn decoded_child_boxes_hold_the_exact_ones() {
        let mut r = Lcg(7);
        for case in 0..20_000 {
            let offset = 10f32.powf(r.f() * 12.0 - 6.0) * if r.f() < 0.5 { -1.0 } else { 1.0 };
            let size = 10f32.powf(r.f() * 10.0 - 6.0);
            let n = 1 + (case % 4);
            let kids: Vec<Child> = (0..n)
                .map(|i| {
                    let lo = Vec3::new(r.f(), r.f(), r.f()) * size + Vec3::splat(offset);
                    // Some children flat on an axis (a triangle's box in its plane).
                    let ext = Vec3::new(r.f(), if i == 1 { 0.0 } else { r.f() }, r.f()) * size;
                    Child {
                        bounds: Aabb { lo, hi: lo + ext },
                        index: i as u32,
                        meta: 4,
                    }
                })
                .collect();
            let q = quantize(&kids);
            let e = |a: usize| ((q.a[3] >> (8 * a)) & 0xff) as i32 - 127;
            let mut all = Aabb::EMPTY;
            kids.iter().for_each(|c| all.grow(&c.bounds));
            for a in 0..3 {
                let step = (e(a) as f32).exp2();
                let finest = (all.hi[a] - all.lo[a]) / 255.0;
                assert!(
                    step <= (2.0 * finest).max(f32::MIN_POSITIVE),
                    "case {case} axis {a}: grid step {step} for a node {} wide",
                    all.hi[a] - all.lo[a]
                );
            }
            for (k, c) in kids.iter().enumerate() {
                let d = decoded(&q, k);
                assert!(
                    contains(&d, &c.bounds),
                    "case {case} child {k}: {d:?} does not hold {:?}",
                    c.bounds
                );
                for a in 0..3 {
                    let tol = 2.0 * (e(a) as f32).exp2() + 4.0 * f32::EPSILON * offset.abs();
                    let (below, above) = (c.bounds.lo[a] - d.lo[a], d.hi[a] - c.bounds.hi[a]);
                    assert!(
                        below <= tol && above <= tol,
                        "case {case} child {k} axis {a}: planes {below}, {above} outside (tolerance {tol})"
                    );
                }
                assert_eq!(kind(&q, k), 4);
            }
            for k in n..4 {
                assert_eq!(kind(&q, k), EMPTY);
            }
        }
    }

    /// Collapsed built trees: every primitive in exactly one leaf, each decoded box holding every
    /// primitive under it, depth halved.
    #[test]
    fn collapsed_trees_hold_every_primitive_once_and_are_half_as_deep() {
        let mut r = Lcg(3);
        for n in [1usize, 2, 3, 5, 17, 100, 1000, 5000] {
            let prims: Vec<Aabb> = (0..n)
                .map(|_| {
                    let lo = Vec3::new(r.f(), r.f(), r.f()) * 100.0;
                    Aabb {
                        lo,
                        hi: lo + Vec3::new(r.f(), r.f(), r.f()),
                    }
                })
                .collect();
            let bin = bvh::build(&prims, 4, bvh::BLAS_STACK);
            let wide = collapse(&bin.nodes);
            let mut seen = vec![0u32; n];
            // (node, the decoded boxes on the way to it)
            let mut stack: Vec<(u32, Vec<Aabb>)> = vec![(0, Vec::new())];
            while let Some((i, above)) = stack.pop() {
                let node = &wide[i as usize];
                for k in 0..4 {
                    let kd = kind(node, k);
                    if kd == EMPTY {
                        continue;
                    }
                    let mut path = above.clone();
                    path.push(decoded(node, k));
                    if kd == INNER {
                        stack.push((node.d[k], path));
                        continue;
                    }
                    for leaf in node.d[k]..node.d[k] + kd {
                        let p = bin.order[leaf as usize] as usize;
                        seen[p] += 1;
                        assert!(
                            path.iter().all(|b| contains(b, &prims[p])),
                            "n {n}: a box on the way to primitive {p} misses it"
                        );
                    }
                }
            }
            assert!(
                seen.iter().all(|&c| c == 1),
                "n {n}: primitives seen {:?}",
                seen.iter().filter(|&&c| c != 1).count()
            );
            let (d2, d4) = (bvh::depth(&bin), depth_of(&wide));
            assert!(
                d4 <= d2.div_ceil(2) && d4 <= MAX_DEPTH,
                "n {n}: binary depth {d2}, wide {d4}"
            );
        }
    }
}
