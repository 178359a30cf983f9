// traverse_bvh — the software traversal: a binary top-level tree per frame over instances and a wide
// bottom-level tree per mesh (renderer/src/bvh.rs builds both, renderer/src/wide.rs collapses the
// bottom level to four children with 8-bit boxes), each walked with a short stack.

const TLAS_STACK: u32 = 32u;

struct BvhNode {
    a_lo: vec3<f32>,
    a_child: u32,
    a_hi: vec3<f32>,
    a_count: u32,
    b_lo: vec3<f32>,
    b_child: u32,
    b_hi: vec3<f32>,
    b_count: u32,
}

@group(0) @binding(3) var<storage, read> tlas: array<BvhNode>;
@group(0) @binding(4) var<storage, read> wide: array<WideNode>;

fn slab(lo: vec3<f32>, hi: vec3<f32>, inv_d: vec3<f32>, o_scaled: vec3<f32>, tmax: f32) -> f32 {
    let t0 = lo * inv_d - o_scaled;
    let t1 = hi * inv_d - o_scaled;
    let tn = max(max(min(t0.x, t1.x), min(t0.y, t1.y)), max(min(t0.z, t1.z), 0.0));
    let tf = min(min(max(t0.x, t1.x), max(t0.y, t1.y)), min(max(t0.z, t1.z), tmax));
    return select(INF, tn, tn <= tf);
}

fn safe_inverse(d: vec3<f32>) -> vec3<f32> {
    let tiny = vec3<f32>(1e-20);
    let s = select(vec3<f32>(1.0), vec3<f32>(-1.0), d < vec3<f32>(0.0));
    return 1.0 / select(d, s * tiny, abs(d) < tiny);
}

// Möller–Trumbore; returns (t, b1, b2) with t < 0 on a miss.
fn intersect_tri(o: vec3<f32>, d: vec3<f32>, tri: Tri, tmax: f32) -> vec3<f32> {
    let p = cross(d, tri.e2);
    let det = dot(tri.e1, p);
    if (det == 0.0) {
        return vec3<f32>(-1.0);
    }
    let inv = 1.0 / det;
    let s = o - tri.v0;
    let b1 = dot(s, p) * inv;
    let q = cross(s, tri.e1);
    let b2 = dot(d, q) * inv;
    let t = dot(tri.e2, q) * inv;
    if (b1 < 0.0 || b2 < 0.0 || b1 + b2 > 1.0 || t <= 0.0 || t >= tmax) {
        return vec3<f32>(-1.0);
    }
    return vec3<f32>(t, b1, b2);
}


// Each body below — the triangle test with its opacity test, the descent into an instance — is written
// once and reached from one call site: the leaves of both children of a node are walked by one loop,
// and `trace_blas` is called once per instance. Written per child, the kernels held 16 inlined copies
// of the opacity test (its bilinear texture fetches) per `trace`, and lavapipe took a minute to
// compile them on a fresh machine (docs/perf.md, "Start-up").

// The leaves of a node's two children that the ray reaches, as one run of triangles (or instances):
// k = 0 .. n0 + n1 walks first0 .. first0 + n0, then first1 .. first1 + n1.
struct LeafRuns {
    first0: u32,
    n0: u32,
    first1: u32,
    n1: u32,
}

fn leaf_runs(n: BvhNode, ta: f32, tb: f32) -> LeafRuns {
    var r = LeafRuns(n.a_child, 0u, n.b_child, 0u);
    if (ta < INF && n.a_count > 0u) {
        r.n0 = n.a_count;
    }
    // A one-leaf tree repeats its leaf as both children (see bvh::flatten): walk it once.
    if (tb < INF && n.b_count > 0u && !(n.b_child == n.a_child && n.b_count == n.a_count)) {
        r.n1 = n.b_count;
    }
    return r;
}

fn leaf_at(r: LeafRuns, k: u32) -> u32 {
    return select(r.first1 + (k - r.n0), r.first0 + k, k < r.n0);
}

// A wide bottom-level node: four children's boxes in 8 bits a plane on a power-of-two grid over the
// node's box (renderer/src/wide.rs; decoded boxes always hold the exact ones), four vec4 loads.
struct WideNode {
    // xyz: origin (f32 bits); w: three biased exponents, 8 bits each.
    a: vec4<u32>,
    // lo_x, lo_y, lo_z, hi_x: one byte per child.
    b: vec4<u32>,
    // hi_y, hi_z, kinds of children 0|1 and 2|3 (16 bits each: 0 none, WIDE_INNER, else a leaf's count).
    c: vec4<u32>,
    // Inner child: node index (from the tree's root); leaf: its first triangle.
    d: vec4<u32>,
}
const WIDE_INNER: u32 = 0xffffu;
// wide::STACK: three pushes per level of a tree at most wide::MAX_DEPTH deep.
const WIDE_STACK: u32 = 96u;

fn cswap(ka: ptr<function, f32>, ia: ptr<function, u32>, kb: ptr<function, f32>, ib: ptr<function, u32>) {
    if (*kb < *ka) {
        let k = *ka; *ka = *kb; *kb = k;
        let i = *ia; *ia = *ib; *ib = i;
    }
}

// Closest hit (any_hit = false) or any hit (true) in one bottom-level tree; object-space ray.
fn trace_blas(root: u32, o: vec3<f32>, d: vec3<f32>, any_hit: bool, seed: u32, best: ptr<function, Hit>) -> bool {
    let inv_d = safe_inverse(d);
    let o_scaled = o * inv_d;
    var stack: array<u32, WIDE_STACK>;
    var sp = 0u;
    var node = root;
    var found = false;
    loop {
        let n = wide[node];
        let origin = bitcast<vec3<f32>>(n.a.xyz);
        let e = vec3<u32>(n.a.w, n.a.w >> 8u, n.a.w >> 16u) & vec3<u32>(0xffu);
        let s = bitcast<vec3<f32>>(e << vec3<u32>(23u));
        let t0x = (origin.x + vec4<f32>(unpack4xU8(n.b.x)) * s.x) * inv_d.x - o_scaled.x;
        let t0y = (origin.y + vec4<f32>(unpack4xU8(n.b.y)) * s.y) * inv_d.y - o_scaled.y;
        let t0z = (origin.z + vec4<f32>(unpack4xU8(n.b.z)) * s.z) * inv_d.z - o_scaled.z;
        let t1x = (origin.x + vec4<f32>(unpack4xU8(n.b.w)) * s.x) * inv_d.x - o_scaled.x;
        let t1y = (origin.y + vec4<f32>(unpack4xU8(n.c.x)) * s.y) * inv_d.y - o_scaled.y;
        let t1z = (origin.z + vec4<f32>(unpack4xU8(n.c.y)) * s.z) * inv_d.z - o_scaled.z;
        let tn = max(max(min(t0x, t1x), min(t0y, t1y)), max(min(t0z, t1z), vec4<f32>(0.0)));
        let tf = min(min(max(t0x, t1x), max(t0y, t1y)), min(max(t0z, t1z), vec4<f32>((*best).t)));
        let kind = vec4<u32>(n.c.z & 0xffffu, n.c.z >> 16u, n.c.w & 0xffffu, n.c.w >> 16u);
        let hit = (tn <= tf) & (kind != vec4<u32>(0u));
        let leaf = hit & (kind != vec4<u32>(WIDE_INNER));
        // The hit leaves' triangles as one run: the body below appears once (see leaf_runs).
        var c = 0u;
        var k = 0u;
        var end = 0u;
        loop {
            if (k >= end) {
                if (c >= 4u) { break; }
                if (leaf[c]) {
                    k = n.d[c];
                    end = k + kind[c];
                }
                c += 1u;
                continue;
            }
            let tri = tris[k];
            let h = intersect_tri(o, d, tri, (*best).t);
            if (h.x > 0.0 && ((tri.flags & TRI_ALPHA) == 0u || !alpha_passes(k, h.y, h.z, seed))) {
                (*best).t = h.x;
                (*best).b1 = h.y;
                (*best).b2 = h.z;
                (*best).tri = k;
                found = true;
                if (any_hit) { return true; }
            }
            k += 1u;
        }
        // Inner children still nearer than the best hit, nearest first.
        let go = hit & !leaf & (tn < vec4<f32>((*best).t));
        var k0 = select(INF, tn.x, go.x);
        var k1 = select(INF, tn.y, go.y);
        var k2 = select(INF, tn.z, go.z);
        var k3 = select(INF, tn.w, go.w);
        var i0 = n.d.x;
        var i1 = n.d.y;
        var i2 = n.d.z;
        var i3 = n.d.w;
        cswap(&k0, &i0, &k1, &i1);
        cswap(&k2, &i2, &k3, &i3);
        cswap(&k0, &i0, &k2, &i2);
        cswap(&k1, &i1, &k3, &i3);
        cswap(&k1, &i1, &k2, &i2);
        if (k0 < INF) {
            // Farthest first, so the nearest of the rest is popped next.
            if (k3 < INF) {
                if (sp < WIDE_STACK) { stack[sp] = root + i3; sp += 1u; } else if (COUNT_STACK_DROPS) { atomicAdd(&counts[Q_STACK_DROPS], 1u); }
            }
            if (k2 < INF) {
                if (sp < WIDE_STACK) { stack[sp] = root + i2; sp += 1u; } else if (COUNT_STACK_DROPS) { atomicAdd(&counts[Q_STACK_DROPS], 1u); }
            }
            if (k1 < INF) {
                if (sp < WIDE_STACK) { stack[sp] = root + i1; sp += 1u; } else if (COUNT_STACK_DROPS) { atomicAdd(&counts[Q_STACK_DROPS], 1u); }
            }
            node = root + i0;
        } else {
            if (sp == 0u) { break; }
            sp -= 1u;
            node = stack[sp];
        }
    }
    return found;
}

fn trace_instance(inst_id: u32, o: vec3<f32>, d: vec3<f32>, any_hit: bool, seed: u32, best: ptr<function, Hit>) -> bool {
    let inst = instances[inst_id];
    var oo = o;
    var od = d;
    if (inst.identity == 0u) {
        // Unnormalised object-space direction keeps t the same in both spaces.
        oo = xform_point(inst.object_from_world, o);
        od = xform_vector(inst.object_from_world, d);
    }
    let hit = trace_blas(inst.blas_root, oo, od, any_hit, seed, best);
    if (hit) {
        (*best).instance = inst_id;
    }
    return hit;
}

// Traces a world-space ray in frame `frame` (index into the scene's frame range).
fn trace(frame: u32, o: vec3<f32>, d: vec3<f32>, tmax: f32, any_hit: bool, seed: u32) -> Hit {
    var best = Hit(tmax, 0.0, 0.0, NONE, NONE);
    let base = frame * params.tlas_nodes_per_frame;
    let inst_base = frame * params.n_instances;
    let inv_d = safe_inverse(d);
    let o_scaled = o * inv_d;
    var stack: array<u32, TLAS_STACK>;
    var sp = 0u;
    var node = base;
    loop {
        let n = tlas[node];
        var ta = slab(n.a_lo, n.a_hi, inv_d, o_scaled, best.t);
        var tb = slab(n.b_lo, n.b_hi, inv_d, o_scaled, best.t);
        let leaves = leaf_runs(n, ta, tb);
        var done = false;
        for (var i = 0u; i < leaves.n0 + leaves.n1; i++) {
            if (trace_instance(inst_base + leaf_at(leaves, i), o, d, any_hit, seed, &best) && any_hit) {
                done = true;
                break;
            }
        }
        if (done) { break; }
        if (n.a_count > 0u) {
            ta = INF;
        }
        if (n.b_count > 0u) {
            tb = INF;
        }
        let go_a = ta < best.t;
        let go_b = tb < best.t;
        if (go_a && go_b) {
            let near_a = ta <= tb;
            if (sp < TLAS_STACK) {
                stack[sp] = base + select(n.a_child, n.b_child, near_a);
                sp += 1u;
            } else if (COUNT_STACK_DROPS) {
                atomicAdd(&counts[Q_STACK_DROPS], 1u);
            }
            node = base + select(n.b_child, n.a_child, near_a);
        } else if (go_a) {
            node = base + n.a_child;
        } else if (go_b) {
            node = base + n.b_child;
        } else {
            if (sp == 0u) { break; }
            sp -= 1u;
            node = stack[sp];
        }
    }
    if (best.instance != NONE) {
        best.instance -= inst_base;
    }
    return best;
}
