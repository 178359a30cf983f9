//! Binned SAH bounding volume hierarchy, built on the CPU, flattened into binary nodes.
//!
//! Each node stores the bounds of both children (Aila & Laine's layout). The same builder serves both
//! levels: top-level trees over instance bounds, one per frame, which the kernels walk in this layout,
//! and bottom-level trees over triangles, which `wide.rs` collapses into 4-wide nodes first.

use glam::Vec3;

use crate::layout::GpuBvhNode;

const BINS: usize = 16;
/// Depth bounds of the trees: the top level's is the kernels' `TLAS_STACK` (`traverse_bvh.wgsl`); the
/// bottom level's binary trees are collapsed into wide ones half as deep, whose stack is `wide::STACK`
/// (`WIDE_STACK`; a test checks both against naga's reading of the WGSL). Trees are built no deeper.
pub const BLAS_STACK: usize = 64;
pub const TLAS_STACK: usize = 32;
/// Cost of one node visit relative to one primitive test.
const TRAVERSAL_COST: f32 = 1.0;

#[derive(Clone, Copy, Debug)]
pub struct Aabb {
    pub lo: Vec3,
    pub hi: Vec3,
}

impl Aabb {
    pub const EMPTY: Aabb = Aabb {
        lo: Vec3::splat(f32::INFINITY),
        hi: Vec3::splat(f32::NEG_INFINITY),
    };

    pub fn grow(&mut self, o: &Aabb) {
        self.lo = self.lo.min(o.lo);
        self.hi = self.hi.max(o.hi);
    }

    pub fn grow_point(&mut self, p: Vec3) {
        self.lo = self.lo.min(p);
        self.hi = self.hi.max(p);
    }

    pub fn half_area(&self) -> f32 {
        let d = (self.hi - self.lo).max(Vec3::ZERO);
        d.x * d.y + d.y * d.z + d.z * d.x
    }

    pub fn centre(&self) -> Vec3 {
        (self.lo + self.hi) * 0.5
    }
}

/// A built hierarchy: GPU nodes (root at index 0, child indices local to this tree) and the primitive
/// order that leaves index into.
#[derive(Debug, Clone)]
pub struct Bvh {
    pub nodes: Vec<GpuBvhNode>,
    /// `order[k]` = the input primitive stored at leaf position k.
    pub order: Vec<u32>,
}

enum Tmp {
    Leaf {
        bounds: Aabb,
        first: u32,
        count: u32,
    },
    Inner {
        bounds: Aabb,
        left: usize,
        right: usize,
    },
}

/// Inner levels a balanced (median-split) tree needs below a node of `n` primitives.
fn balanced_levels(n: usize, max_leaf: usize) -> usize {
    let leaves = n.div_ceil(max_leaf);
    (usize::BITS - (leaves.max(1) - 1).leading_zeros()) as usize
}

/// Builds a tree over `prims` with at most `max_leaf` primitives per leaf and at most `max_depth` inner
/// nodes on any root-to-leaf path, so a traversal stack of `max_depth` entries can never be full.
///
/// SAH decides every split while the depth budget allows; a node whose balanced subtree would need all
/// the budget left is split at its centroid median instead (each such split halves the node, so the
/// rest of its subtree fits exactly). Degenerate inputs — exponentially spaced primitives, which SAH
/// peels off a few at a time — thus get a tree the kernels walk correctly instead of a deep one.
///
/// Panics if even a balanced tree would be deeper than `max_depth` (more than 2^max_depth · max_leaf
/// primitives).
pub fn build(prims: &[Aabb], max_leaf: usize, max_depth: usize) -> Bvh {
    assert!(!prims.is_empty(), "a BVH needs at least one primitive");
    let max_leaf = max_leaf.max(1);
    assert!(
        balanced_levels(prims.len(), max_leaf) <= max_depth,
        "{} primitives cannot fit a tree {max_depth} levels deep",
        prims.len()
    );
    let centres: Vec<Vec3> = prims.iter().map(Aabb::centre).collect();
    let mut order: Vec<u32> = (0..prims.len() as u32).collect();
    let mut tmp: Vec<Tmp> = Vec::with_capacity(prims.len() * 2 / max_leaf.max(1) + 1);
    tmp.push(Tmp::Leaf {
        bounds: Aabb::EMPTY,
        first: 0,
        count: 0,
    });
    // (range start, range end, slot in tmp to fill, inner nodes above it)
    let mut stack = vec![(0usize, prims.len(), 0usize, 0usize)];
    while let Some((start, end, slot, above)) = stack.pop() {
        let idx = &mut order[start..end];
        let mut bounds = Aabb::EMPTY;
        let mut cb = Aabb::EMPTY;
        for &i in idx.iter() {
            bounds.grow(&prims[i as usize]);
            cb.grow_point(centres[i as usize]);
        }
        let n = idx.len();
        let budget = max_depth - above;
        let mid = if budget == 0 {
            None // SAH would split even a small leaf when that looks cheaper: not past the budget
        } else if n > max_leaf && balanced_levels(n, max_leaf) >= budget {
            Some(median_split(idx, &centres, &cb))
        } else {
            sah_split(prims, &centres, idx, &bounds, &cb, max_leaf)
        };
        match mid {
            None => {
                tmp[slot] = Tmp::Leaf {
                    bounds,
                    first: start as u32,
                    count: n as u32,
                }
            }
            Some(m) => {
                let left = tmp.len();
                tmp.push(Tmp::Leaf {
                    bounds: Aabb::EMPTY,
                    first: 0,
                    count: 0,
                });
                tmp.push(Tmp::Leaf {
                    bounds: Aabb::EMPTY,
                    first: 0,
                    count: 0,
                });
                tmp[slot] = Tmp::Inner {
                    bounds,
                    left,
                    right: left + 1,
                };
                stack.push((start + m, end, left + 1, above + 1));
                stack.push((start, start + m, left, above + 1));
            }
        }
    }
    Bvh {
        nodes: flatten(&tmp),
        order,
    }
}

/// Splits `idx` at the median centroid along the widest centroid axis; returns the left count (n / 2).
fn median_split(idx: &mut [u32], centres: &[Vec3], cb: &Aabb) -> usize {
    let extent = cb.hi - cb.lo;
    let axis = if extent.x >= extent.y && extent.x >= extent.z {
        0
    } else if extent.y >= extent.z {
        1
    } else {
        2
    };
    let m = idx.len() / 2;
    idx.select_nth_unstable_by(m, |&a, &b| {
        centres[a as usize][axis].total_cmp(&centres[b as usize][axis])
    });
    m
}

/// The SAH decision for a node: the left count of its split, or `None` to make it a leaf.
fn sah_split(
    prims: &[Aabb],
    centres: &[Vec3],
    idx: &mut [u32],
    bounds: &Aabb,
    cb: &Aabb,
    max_leaf: usize,
) -> Option<usize> {
    let n = idx.len();
    let split = if n <= 1 {
        None
    } else {
        find_split(prims, centres, idx, bounds, cb)
    };
    let leaf_cost = n as f32;
    match split {
        Some((axis, pos, cost)) if cost < leaf_cost || n > max_leaf => {
            let mut m = partition(idx, |i| centres[i as usize][axis] < pos);
            if m == 0 || m == n {
                m = n / 2; // all centroids on one side of every bin boundary: split by count
            }
            Some(m)
        }
        None if n > max_leaf => Some(n / 2), // coincident centroids
        _ => None,
    }
}

/// Inner nodes on the longest root-to-leaf path (the most entries a traversal stack ever holds).
pub fn depth(bvh: &Bvh) -> usize {
    depth_of(&bvh.nodes)
}

/// [`depth`] of flattened nodes.
pub fn depth_of(nodes: &[GpuBvhNode]) -> usize {
    let mut max = 0;
    let mut stack = vec![(0u32, 1usize)];
    while let Some((i, d)) = stack.pop() {
        max = max.max(d);
        let n = &nodes[i as usize];
        for (child, count) in [(n.a_child, n.a_count), (n.b_child, n.b_count)] {
            if count == 0 {
                stack.push((child, d + 1));
            }
        }
    }
    max
}

/// Best SAH split over three axes: (axis, centroid position, cost in primitive-test units).
fn find_split(
    prims: &[Aabb],
    centres: &[Vec3],
    idx: &[u32],
    bounds: &Aabb,
    cb: &Aabb,
) -> Option<(usize, f32, f32)> {
    let parent_area = bounds.half_area().max(f32::MIN_POSITIVE);
    let mut best: Option<(usize, f32, f32)> = None;
    for axis in 0..3 {
        let (lo, hi) = (cb.lo[axis], cb.hi[axis]);
        if hi - lo <= f32::EPSILON * lo.abs().max(hi.abs()).max(1e-30) {
            continue;
        }
        let scale = BINS as f32 / (hi - lo);
        let mut bin_bounds = [Aabb::EMPTY; BINS];
        let mut bin_count = [0u32; BINS];
        for &i in idx {
            let c = centres[i as usize];
            let b = (((c[axis] - lo) * scale) as usize).min(BINS - 1);
            bin_count[b] += 1;
            bin_bounds[b].grow(&prims[i as usize]);
        }
        let mut right_area = [0.0f32; BINS];
        let mut acc = Aabb::EMPTY;
        let mut cnt = 0;
        let mut right_count = [0u32; BINS];
        for b in (1..BINS).rev() {
            acc.grow(&bin_bounds[b]);
            cnt += bin_count[b];
            right_area[b] = acc.half_area();
            right_count[b] = cnt;
        }
        let mut left = Aabb::EMPTY;
        let mut left_count = 0;
        for b in 0..BINS - 1 {
            left.grow(&bin_bounds[b]);
            left_count += bin_count[b];
            if left_count == 0 || right_count[b + 1] == 0 {
                continue;
            }
            let cost = TRAVERSAL_COST
                + (left.half_area() * left_count as f32
                    + right_area[b + 1] * right_count[b + 1] as f32)
                    / parent_area;
            if best.is_none_or(|(_, _, c)| cost < c) {
                best = Some((axis, lo + (b + 1) as f32 / scale, cost));
            }
        }
    }
    best
}

fn partition(idx: &mut [u32], pred: impl Fn(u32) -> bool) -> usize {
    let mut m = 0;
    for k in 0..idx.len() {
        if pred(idx[k]) {
            idx.swap(k, m);
            m += 1;
        }
    }
    m
}

fn child_ref(tmp: &[Tmp], t: usize, gpu_index: &[u32]) -> (Aabb, u32, u32) {
    match tmp[t] {
        Tmp::Leaf {
            bounds,
            first,
            count,
        } => (bounds, first, count),
        Tmp::Inner { bounds, .. } => (bounds, gpu_index[t], 0),
    }
}

fn flatten(tmp: &[Tmp]) -> Vec<GpuBvhNode> {
    // Interior nodes get GPU indices in depth-first order, so a parent sits just before its left subtree.
    let mut gpu_index = vec![u32::MAX; tmp.len()];
    let mut interior = Vec::new();
    let mut stack = vec![0usize];
    while let Some(t) = stack.pop() {
        if let Tmp::Inner { left, right, .. } = tmp[t] {
            gpu_index[t] = interior.len() as u32;
            interior.push(t);
            stack.push(right);
            stack.push(left);
        }
    }
    let node = |a: (Aabb, u32, u32), b: (Aabb, u32, u32)| GpuBvhNode {
        a_lo: a.0.lo.into(),
        a_child: a.1,
        a_hi: a.0.hi.into(),
        a_count: a.2,
        b_lo: b.0.lo.into(),
        b_child: b.1,
        b_hi: b.0.hi.into(),
        b_count: b.2,
    };
    if interior.is_empty() {
        // The whole tree is one leaf. The root still needs two children, and an "empty" box would not
        // stay empty in the slab test (±inf bounds swap under negative ray directions), so the leaf is
        // split in two, or repeated when it holds one primitive (testing it twice changes nothing).
        let (bounds, first, count) = child_ref(tmp, 0, &gpu_index);
        let half = (count / 2).max(1);
        let b = if count > 1 {
            (bounds, first + half, count - half)
        } else {
            (bounds, first, count)
        };
        return vec![node((bounds, first, half), b)];
    }
    interior
        .iter()
        .map(|&t| match tmp[t] {
            Tmp::Inner { left, right, .. } => node(
                child_ref(tmp, left, &gpu_index),
                child_ref(tmp, right, &gpu_index),
            ),
            Tmp::Leaf { .. } => unreachable!(),
        })
        .collect()
}

/// Sum of the SAH costs of every node (for tests and build reports).
pub fn sah_cost(bvh: &Bvh) -> f32 {
    let area = |lo: [f32; 3], hi: [f32; 3]| {
        Aabb {
            lo: lo.into(),
            hi: hi.into(),
        }
        .half_area()
    };
    let n0 = &bvh.nodes[0];
    let root = {
        let mut b = Aabb {
            lo: n0.a_lo.into(),
            hi: n0.a_hi.into(),
        };
        b.grow(&Aabb {
            lo: n0.b_lo.into(),
            hi: n0.b_hi.into(),
        });
        b.half_area().max(f32::MIN_POSITIVE)
    };
    let mut cost = 0.0;
    for n in &bvh.nodes {
        for (lo, hi, count) in [(n.a_lo, n.a_hi, n.a_count), (n.b_lo, n.b_hi, n.b_count)] {
            let a = area(lo, hi) / root;
            cost += if count > 0 {
                a * count as f32
            } else {
                a * TRAVERSAL_COST
            };
        }
    }
    cost
}

#[cfg(test)]
mod tests {
    use super::*;

    fn boxes(n: usize) -> Vec<Aabb> {
        // A deterministic scatter of small boxes.
        (0..n)
            .map(|i| {
                let h = (i as u32).wrapping_mul(2654435761);
                let p = Vec3::new(
                    (h & 1023) as f32,
                    ((h >> 10) & 1023) as f32,
                    ((h >> 20) & 1023) as f32,
                );
                Aabb {
                    lo: p,
                    hi: p + Vec3::splat(1.0 + (i % 7) as f32),
                }
            })
            .collect()
    }

    /// Every primitive appears in exactly one leaf (a lone primitive may appear twice in a one-leaf
    /// tree), no leaf holds more than `max_leaf` (the top-level kernel traces one instance per leaf),
    /// and each child box contains what is below it.
    fn check(bvh: &Bvh, prims: &[Aabb], max_leaf: usize) {
        let mut seen = vec![0u32; prims.len()];
        let mut stack = vec![0u32];
        while let Some(i) = stack.pop() {
            let n = &bvh.nodes[i as usize];
            for (lo, hi, child, count) in [
                (n.a_lo, n.a_hi, n.a_child, n.a_count),
                (n.b_lo, n.b_hi, n.b_child, n.b_count),
            ] {
                let b = Aabb {
                    lo: lo.into(),
                    hi: hi.into(),
                };
                if count == 0 {
                    stack.push(child);
                    continue;
                }
                assert!(
                    count as usize <= max_leaf,
                    "a leaf of {count} primitives (at most {max_leaf})"
                );
                for k in child..child + count {
                    let p = bvh.order[k as usize] as usize;
                    seen[p] += 1;
                    assert!(prims[p].lo.cmpge(b.lo).all() && prims[p].hi.cmple(b.hi).all());
                }
            }
        }
        let lone = prims.len() == 1 && seen[0] == 2;
        assert!(
            lone || seen.iter().all(|&s| s == 1),
            "each primitive in exactly one leaf: {seen:?}"
        );
    }

    #[test]
    fn covers_every_primitive_once() {
        for n in [1, 2, 3, 5, 64, 1000, 20_000] {
            let prims = boxes(n);
            let bvh = build(&prims, 4, BLAS_STACK);
            check(&bvh, &prims, 4);
        }
    }

    #[test]
    fn coincident_primitives_still_split() {
        let prims = vec![
            Aabb {
                lo: Vec3::ZERO,
                hi: Vec3::ONE
            };
            100
        ];
        let bvh = build(&prims, 4, BLAS_STACK);
        check(&bvh, &prims, 4);
        assert!(bvh.nodes.len() > 1);
    }

    #[test]
    fn sah_beats_a_degenerate_tree() {
        // A SAH tree over scattered boxes costs far less than testing every box.
        let prims = boxes(4096);
        let bvh = build(&prims, 4, BLAS_STACK);
        assert!(
            sah_cost(&bvh) < 4096.0 * 0.05,
            "SAH cost {}",
            sah_cost(&bvh)
        );
    }

    /// 10⁵ boxes along a line whose sizes grow as the 10th power of their position: binned SAH cuts off
    /// the largest few sixteenths at every level (measured: depth 26, where a balanced tree needs 15).
    /// Below the kernels' stacks, so it tests only a smaller budget.
    fn degenerate() -> Vec<Aabb> {
        let n = 100_000;
        (0..n)
            .map(|i| {
                let c = Vec3::new(i as f32 * 1e-3, 0.0, 0.0);
                let half = 1e12 * (i as f32 / n as f32).powi(10) + 1e-3;
                Aabb {
                    lo: c - Vec3::splat(half),
                    hi: c + Vec3::splat(half),
                }
            })
            .collect()
    }

    /// `n` parallel plates one unit apart along x, `half` wide in y and z: each x-split changes the
    /// boxes' areas by less than f32 resolves next to the plates' own area, so binned SAH sees every
    /// split cost the same and peels the first sixteenth off at every level — a chain far deeper than
    /// any stack (measured: 90 levels for 40 000 plates 10¹² wide, 67 for 1000 plates 10¹¹ wide with
    /// one primitive per leaf).
    fn plates(n: usize, half: f32) -> Vec<Aabb> {
        (0..n)
            .map(|i| {
                let x = i as f32;
                Aabb {
                    lo: Vec3::new(x, -half, -half),
                    hi: Vec3::new(x, half, half),
                }
            })
            .collect()
    }

    /// Boxes nested at a corner, each 2^(1/4) times the last (from 2^-60 to 2^60): SAH splits off
    /// the largest one or two at every level (measured: 46 levels with one primitive per leaf).
    fn nested(n: usize) -> Vec<Aabb> {
        (0..n)
            .map(|i| Aabb {
                lo: Vec3::ZERO,
                hi: Vec3::splat((-60.0 + 120.0 * i as f32 / (n - 1) as f32).exp2()),
            })
            .collect()
    }

    /// The kernels' traversal (`trace_blas` and `trace` in common.wgsl: both child boxes tested by the
    /// same slab test, leaves tested at once, the nearer inner child next and the farther pushed — or
    /// dropped when `stack` entries are in use) of a ray that hits no primitive, so nothing is culled:
    /// (the most stack entries in use, pushes dropped). No hit is the worst case for the stack: a hit
    /// only shortens the ray and culls boxes.
    fn walk(nodes: &[GpuBvhNode], o: Vec3, d: Vec3, stack: usize) -> (usize, usize) {
        const INF: f32 = 3.0e38;
        let slab = |lo: [f32; 3], hi: [f32; 3], inv_d: Vec3, o_scaled: Vec3| {
            let t0 = Vec3::from(lo) * inv_d - o_scaled;
            let t1 = Vec3::from(hi) * inv_d - o_scaled;
            let tn =
                t0.x.min(t1.x)
                    .max(t0.y.min(t1.y))
                    .max(t0.z.min(t1.z).max(0.0));
            let tf =
                t0.x.max(t1.x)
                    .min(t0.y.max(t1.y))
                    .min(t0.z.max(t1.z).min(INF));
            if tn <= tf { tn } else { INF }
        };
        // safe_inverse
        let inv_d = Vec3::from_array(d.to_array().map(|c| {
            1.0 / if c.abs() < 1e-20 {
                1e-20f32.copysign(c)
            } else {
                c
            }
        }));
        let o_scaled = o * inv_d;
        let (mut entries, mut used, mut dropped) = (Vec::new(), 0usize, 0usize);
        let mut node = 0u32;
        loop {
            let n = &nodes[node as usize];
            let mut ta = slab(n.a_lo, n.a_hi, inv_d, o_scaled);
            let mut tb = slab(n.b_lo, n.b_hi, inv_d, o_scaled);
            // Leaves are tested here (and hit nothing): neither is a child to go to.
            if n.a_count > 0 {
                ta = INF;
            }
            if n.b_count > 0 {
                tb = INF;
            }
            let (go_a, go_b) = (ta < INF, tb < INF);
            if go_a && go_b {
                let near_a = ta <= tb;
                if entries.len() < stack {
                    entries.push(if near_a { n.b_child } else { n.a_child });
                    used = used.max(entries.len());
                } else {
                    dropped += 1;
                }
                node = if near_a { n.a_child } else { n.b_child };
            } else if go_a {
                node = n.a_child;
            } else if go_b {
                node = n.b_child;
            } else {
                match entries.pop() {
                    Some(next) => node = next,
                    None => break,
                }
            }
        }
        (used, dropped)
    }

    /// The most stack entries and the pushes dropped over a fan of 32×32 rays from `o` around `d`.
    fn worst_walk(bvh: &Bvh, o: Vec3, d: Vec3, stack: usize) -> (usize, usize) {
        let (u, v) = (d.any_orthonormal_pair().0, d.any_orthonormal_pair().1);
        let mut worst = (0, 0);
        for j in 0..32 {
            for k in 0..32 {
                let dir = d + (j as f32 - 15.5) * 1e-3 * u + (k as f32 - 15.5) * 1e-3 * v;
                let (used, dropped) = walk(&bvh.nodes, o, dir.normalize(), stack);
                worst = (worst.0.max(used), worst.1 + dropped);
            }
        }
        worst
    }

    /// Whatever SAH would build, no path has more inner nodes than the budget (the kernels' stack),
    /// and every primitive is still in exactly one leaf — on inputs where SAH alone goes deeper than
    /// the budget, so the bound is what holds the depth: at 20 levels, at the bottom-level trees'
    /// `BLAS_STACK` and, with one primitive per leaf, at the top-level trees' `TLAS_STACK`. Each
    /// bounded tree uses its budget to within two levels (the bound is not met by accident).
    #[test]
    fn depth_is_bounded_on_degenerate_input() {
        let cases: [(&str, Vec<Aabb>, usize, usize); 5] = [
            ("powers", degenerate(), 4, 20),
            ("plates", plates(40_000, 1e12), 4, BLAS_STACK),
            ("plates", plates(1000, 1e11), 1, TLAS_STACK),
            ("nested", nested(481), 1, TLAS_STACK),
            ("nested", nested(481), 4, TLAS_STACK),
        ];
        for (name, prims, leaf, limit) in cases {
            let free = depth(&build(&prims, leaf, 100_000));
            let t = build(&prims, leaf, limit);
            eprintln!(
                "{name} ({} primitives, {leaf} a leaf): SAH alone depth {free}; limit {limit}: depth {}",
                prims.len(),
                depth(&t)
            );
            assert!(
                free > limit,
                "{name}: SAH alone builds depth {free}: the input does not test the limit {limit}"
            );
            assert!(
                depth(&t) <= limit && depth(&t) + 2 >= limit,
                "{name}, limit {limit}: depth {}",
                depth(&t)
            );
            check(&t, &prims, leaf);
        }
        let few = boxes(4096);
        for limit in [10, 11, 14] {
            let t = build(&few, 4, limit);
            assert!(depth(&t) <= limit, "limit {limit}: depth {}", depth(&t));
            check(&t, &few, 4);
        }
    }

    /// The kernels' stack discipline, simulated over the trees the builder makes for the plates (rays
    /// along the stack, from far out on the side where the traversal pushes at every level): within
    /// the budget nothing is dropped, and no stack holds more than depth − 1 entries; the same plates
    /// without the bound drop pushes on both stacks — what the bound and the kernels'
    /// `COUNT_STACK_DROPS` check guard against. (`stack_depth.rs` counts drops on the device.)
    #[test]
    fn traversal_stacks_never_overflow_within_the_budget() {
        for (prims, leaf, stack) in [
            (plates(40_000, 1e12), 4, BLAS_STACK),
            (plates(1000, 1e11), 1, TLAS_STACK),
        ] {
            let far = Vec3::new(prims.len() as f32 * 101.0, 0.0, 0.0);
            let t = build(&prims, leaf, stack);
            let (used, dropped) = worst_walk(&t, far, Vec3::NEG_X, stack);
            eprintln!(
                "{} plates, stack {stack}: tree depth {}, at most {used} entries, {dropped} dropped",
                prims.len(),
                depth(&t)
            );
            assert_eq!(dropped, 0, "stack {stack}");
            assert!(
                used < depth(&t) && used + 4 >= stack,
                "stack {stack}: {used} entries used"
            );
            let free = build(&prims, leaf, 100_000);
            let (used, dropped) = worst_walk(&free, far, Vec3::NEG_X, stack);
            eprintln!(
                "  without the bound: depth {}, {used} entries, {dropped} pushes dropped",
                depth(&free)
            );
            assert!(
                dropped > 0,
                "stack {stack}: the unbounded tree overflows no stack"
            );
        }
    }

    /// The stack sizes the builder honours are the ones the WGSL declares (read by naga).
    #[test]
    fn stack_sizes_match_the_shaders() {
        let src = crate::shaders::module_source("intersect.wgsl");
        let module = naga::front::wgsl::parse_str(&src).unwrap();
        for (name, value) in [
            ("WIDE_STACK", crate::wide::STACK),
            ("TLAS_STACK", TLAS_STACK),
        ] {
            let c = module
                .constants
                .iter()
                .map(|(_, c)| c)
                .find(|c| c.name.as_deref() == Some(name))
                .unwrap_or_else(|| panic!("{name} is not declared in traverse_bvh.wgsl"));
            match module.global_expressions[c.init] {
                naga::Expression::Literal(naga::Literal::U32(v)) => {
                    assert_eq!(v as usize, value, "{name}")
                }
                ref e => panic!("{name} is {e:?}"),
            }
        }
    }
}
