// common.wgsl — shared by every wavefront kernel: the host↔shader structs (mirrored in
// renderer/src/layout.rs and checked there against naga's reflection of the modules; the trees' and
// the acceleration structures' own structs are in the traversal files), the bindings, the
// sampler, the geometry helpers and the materials. Each kernel module is this file, one traversal file
// (traverse_bvh.wgsl or traverse_ray_query.wgsl, which define `trace`) and one stage file.

const PI: f32 = 3.14159265358979;
const INV_PI: f32 = 0.318309886183791;
const INF: f32 = 3.0e38;
const NONE: u32 = 0xffffffffu;
const RR_DEPTH: u32 = 5u;
const WG: u32 = 64u;
// Debug check of the software traversal (RendererOptions::count_stack_drops): count every push dropped
// because a stack was full in counts[Q_STACK_DROPS]. Off, the count is compiled out; either way a push
// is only dropped when the stack is full, which the BVH builder's depth bound rules out. Declared here,
// so every module takes the same pipeline constants.
override COUNT_STACK_DROPS: bool = false;
// Triangle flag (in Tri.flags): the material has alpha, so hits need a stochastic opacity test.
const TRI_ALPHA: u32 = 1u;
// Material flags.
const MAT_MASK: u32 = 1u;
const MAT_BLEND: u32 = 2u;
// Light kinds.
const LIGHT_TRIANGLE: u32 = 0u;
const LIGHT_POINT: u32 = 1u;
const LIGHT_DIRECTIONAL: u32 = 2u;

struct Params {
    width: u32,
    height: u32,
    max_depth: u32,
    spp: u32,
    // Paths of a wave are numbered from here within the chunk: path g is sample g % spp of pixel g / spp.
    wave_base: u32,
    wave_count: u32,
    n_pixels: u32,
    seed: u32,
    lambert: u32,
    n_instances: u32,
    n_punctual: u32,
    n_lights: u32,
    tlas_nodes_per_frame: u32,
    frame_count: u32,
    // Capacity of each half of `rays`.
    queue_capacity: u32,
    // SAMPLER_OWEN_SOBOL or SAMPLER_INDEPENDENT.
    sampler: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
    pad3: u32,
    env: vec4<f32>,
    // x: camera near distance, y: distance used for rays to infinity, z: directional-light disc area.
    extent: vec4<f32>,
    // Sobol direction numbers: sobol[k] holds bit k's column for dimensions 0..3.
    sobol: array<vec4<u32>, 32>,
}

struct Camera {
    // xyz: position, w: 0 perspective, 1 orthographic.
    origin: vec4<f32>,
    right: vec4<f32>,
    up: vec4<f32>,
    forward: vec4<f32>,
}

struct Instance {
    world_from_object: mat3x4<f32>,
    object_from_world: mat3x4<f32>,
    blas_root: u32,
    identity: u32,
    light_base: u32,
    pad: u32,
}

// Intersection data, in BVH leaf order.
struct Tri {
    v0: vec3<f32>,
    flags: u32,
    e1: vec3<f32>,
    pad0: u32,
    e2: vec3<f32>,
    pad1: u32,
}

// Shading data, same order as Tri.
struct TriInfo {
    v: array<u32, 3>,
    material: u32,
}

struct Vertex {
    p: vec3<f32>,
    u: f32,
    n: vec3<f32>,
    v: f32,
}

struct TexSlot {
    m0: vec3<f32>,
    image: u32,
    m1: vec3<f32>,
    // bits 0-1 wrap S, 2-3 wrap T (0 repeat, 1 clamp, 2 mirror), bit 4 nearest.
    sampler: u32,
}

struct Material {
    base_color: vec4<f32>,
    emissive: vec3<f32>,
    alpha_cutoff: f32,
    metallic: f32,
    roughness: f32,
    flags: u32,
    pad: u32,
    base_tex: TexSlot,
    mr_tex: TexSlot,
    emissive_tex: TexSlot,
}

struct ImageInfo {
    offset: u32,
    width: u32,
    height: u32,
    pad: u32,
}

struct Light {
    kind: u32,
    // Triangle lights: instance and triangle; punctual lights: index into this frame's punctual array.
    instance: u32,
    index: u32,
    pad: u32,
}

struct AliasEntry {
    q: f32,
    alias_index: u32,
    pmf: f32,
    pad: u32,
}

struct Punctual {
    // Point: position; directional: travel direction.
    pos_or_dir: vec4<f32>,
    // Point: intensity [W/sr]; directional: irradiance.
    value: vec4<f32>,
}

struct Pixel {
    // Index into the scene's frame range (for the per-frame arrays).
    frame: u32,
    x: u32,
    y: u32,
    // The pixel's sequence seed, hash of (run seed, absolute frame, x, y), computed on the host
    // (`sampler::pixel_seed`): a sample never depends on which frame range carried it.
    seed: u32,
    // The pixel's first sample index in this batch: its samples are first_sample .. first_sample + spp.
    // Per pixel, because an adaptive schedule sends pixels of different sample counts in one job.
    first_sample: u32,
}

// ---- queue payloads (one struct per queue) ----

struct PathState {
    radiance: vec3<f32>,
    // Solid-angle pdf of the BSDF sample that produced the current ray (for MIS on emitter hits).
    bsdf_pdf: f32,
    throughput: vec3<f32>,
    // Bit 0 (TALLY_INVALID): the path went numerically wrong; its sample is then dropped and counted.
    // Bits 8–19: the closest-hit rays it traced; bits 20–31: its shadow rays (each at most the
    // maximum depth, 64): a sample's cost, which `accumulate` adds to its pixel.
    tally: u32,
}

const TALLY_INVALID: u32 = 1u;
const TALLY_RAY: u32 = 256u;
const TALLY_SHADOW: u32 = 1048576u;

// Rays (closest-hit and shadow) a path's tally counts.
fn tally_rays(t: u32) -> u32 {
    return ((t >> 8u) & 0xfffu) + (t >> 20u);
}

struct RayWork {
    origin: vec3<f32>,
    path: u32,
    dir: vec3<f32>,
    // Path segments including this ray (the camera ray is segment 1).
    depth: u32,
}

struct HitWork {
    ray: u32,
    tri: u32,
    instance: u32,
    t: f32,
    b1: f32,
    b2: f32,
    pad0: u32,
    pad1: u32,
}

struct ShadowWork {
    origin: vec3<f32>,
    path: u32,
    dir: vec3<f32>,
    tmax: f32,
    contribution: vec3<f32>,
    depth: u32,
}

struct PixelAccum {
    sum: vec3<f32>,
    count: u32,
    // Rays its samples traced in this batch, finite or not (the renderer's counters, per pixel).
    rays: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

struct Bounce {
    // Which half of `rays` is this bounce's input (the other half receives the next bounce).
    parity: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

// Workgroup counts of one indirect dispatch (what dispatch_workgroups_indirect reads).
struct DispatchArgs {
    x: u32,
    y: u32,
    z: u32,
}

// The indirect dispatches of one bounce, written by the prepare kernels (prepare.wgsl).
struct IndirectArgs {
    intersect: DispatchArgs,
    shade: DispatchArgs,
    escaped: DispatchArgs,
    shadow: DispatchArgs,
}

// Queue counters: 0/1 ray queues (by parity), 2 hits, 3 misses, 4 shadow rays, 5 rays traced,
// 6 shadow rays traced, 7 non-finite samples dropped, 8 traversal pushes dropped (COUNT_STACK_DROPS).
const Q_HITS: u32 = 2u;
const Q_MISSES: u32 = 3u;
const Q_SHADOWS: u32 = 4u;
const Q_RAYS_TRACED: u32 = 5u;
const Q_SHADOWS_TRACED: u32 = 6u;
const Q_NONFINITE: u32 = 7u;
const Q_STACK_DROPS: u32 = 8u;

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> cameras: array<Camera>;
@group(0) @binding(2) var<storage, read> instances: array<Instance>;
@group(0) @binding(5) var<storage, read> tris: array<Tri>;
@group(0) @binding(6) var<storage, read> tri_info: array<TriInfo>;
@group(0) @binding(7) var<storage, read> vertices: array<Vertex>;
@group(0) @binding(8) var<storage, read> materials: array<Material>;
@group(0) @binding(9) var<storage, read> images: array<ImageInfo>;
@group(0) @binding(10) var<storage, read> texels: array<u32>;
@group(0) @binding(11) var<storage, read> lights: array<Light>;
@group(0) @binding(12) var<storage, read> alias_table: array<AliasEntry>;
@group(0) @binding(13) var<storage, read> punctual: array<Punctual>;
@group(0) @binding(14) var<storage, read> tri_light: array<u32>;
@group(0) @binding(15) var<storage, read> pixels: array<Pixel>;

@group(1) @binding(0) var<uniform> bounce: Bounce;
@group(1) @binding(1) var<storage, read_write> paths: array<PathState>;
@group(1) @binding(2) var<storage, read_write> rays: array<RayWork>;
@group(1) @binding(3) var<storage, read_write> hits: array<HitWork>;
@group(1) @binding(4) var<storage, read_write> misses: array<u32>;
@group(1) @binding(5) var<storage, read_write> shadows: array<ShadowWork>;
@group(1) @binding(6) var<storage, read_write> counts: array<atomic<u32>, 9>;
@group(1) @binding(7) var<storage, read_write> accum: array<PixelAccum>;

// ---------------------------------------------------------------------------------------------
// Hashing and the sampler: Owen-scrambled, index-shuffled Sobol (Burley 2020, "Practical Hash-based
// Owen Scrambling"), 4 dimensions per group; groups are decorrelated by their seeds ("padding").
// ---------------------------------------------------------------------------------------------

fn hash_u32(x_in: u32) -> u32 {
    var x = x_in;
    x ^= x >> 16u;
    x *= 0x7feb352du;
    x ^= x >> 15u;
    x *= 0x846ca68bu;
    x ^= x >> 16u;
    return x;
}

fn hash_combine(seed: u32, v: u32) -> u32 {
    return seed ^ (hash_u32(v) + 0x9e3779b9u + (seed << 6u) + (seed >> 2u));
}

fn laine_karras(x_in: u32, seed: u32) -> u32 {
    var x = x_in + seed;
    x ^= x * 0x6c50b47cu;
    x ^= x * 0xb82f1e52u;
    x ^= x * 0xc7afe638u;
    x ^= x * 0x8d22f6e6u;
    return x;
}

fn nested_uniform_scramble(x: u32, seed: u32) -> u32 {
    return reverseBits(laine_karras(reverseBits(x), seed));
}

// All 32 columns, each masked by its bit, rather than a loop until the index's last set bit: the
// trip count is the same on every lane, so `params.sobol[k]` is one load for the whole SIMD group
// instead of a gather per lane, and no lane waits on another's highest bit (a scrambled index has
// bits everywhere, so the loop ran ~32 times anyway). The same XOR of the same columns.
fn sobol4(index: u32) -> vec4<u32> {
    var r = vec4<u32>(0u);
    for (var k = 0u; k < 32u; k++) {
        r ^= params.sobol[k] & vec4<u32>(0u - ((index >> k) & 1u));
    }
    return r;
}

fn to_unit(x: vec4<u32>) -> vec4<f32> {
    // Top 24 bits: exact in f32 and strictly below 1.
    return vec4<f32>(x >> vec4<u32>(8u)) * (1.0 / 16777216.0);
}

const SAMPLER_OWEN_SOBOL: u32 = 0u;
const SAMPLER_INDEPENDENT: u32 = 1u;

// PCG4D (Jarzynski & Olano 2020, "Hash Functions for GPU Rendering"): four well-mixed words from four.
fn pcg4d(v_in: vec4<u32>) -> vec4<u32> {
    var v = v_in * 1664525u + 1013904223u;
    v.x += v.y * v.w;
    v.y += v.z * v.x;
    v.z += v.x * v.y;
    v.w += v.y * v.z;
    v ^= v >> vec4<u32>(16u);
    v.x += v.y * v.w;
    v.y += v.z * v.x;
    v.z += v.x * v.y;
    v.w += v.y * v.z;
    return v;
}

// Sample `index` of the 4-D group `group` of the pixel sequence `pixel_seed`, as 32-bit fixed point.
fn sample4_bits(pixel_seed: u32, group: u32, index: u32) -> vec4<u32> {
    if (params.sampler == SAMPLER_INDEPENDENT) {
        // pixel_seed already hashes (seed, frame, x, y); the group names the dimensions.
        return pcg4d(vec4<u32>(pixel_seed, group, index, 0x2545f491u));
    }
    let seed = hash_combine(pixel_seed, group);
    let s = sobol4(nested_uniform_scramble(index, seed));
    return vec4<u32>(
        nested_uniform_scramble(s.x, hash_combine(seed, 1u)),
        nested_uniform_scramble(s.y, hash_combine(seed, 2u)),
        nested_uniform_scramble(s.z, hash_combine(seed, 3u)),
        nested_uniform_scramble(s.w, hash_combine(seed, 4u)),
    );
}

fn sample4(pixel_seed: u32, group: u32, index: u32) -> vec4<f32> {
    return to_unit(sample4_bits(pixel_seed, group, index));
}

// High 32 bits of the 64-bit product a·b: floor(a·b / 2^32), exact.
fn mul_hi(a: u32, b: u32) -> u32 {
    let a_lo = a & 0xffffu;
    let a_hi = a >> 16u;
    let b_lo = b & 0xffffu;
    let b_hi = b >> 16u;
    let lo_lo = a_lo * b_lo;
    let hi_lo = a_hi * b_lo;
    let lo_hi = a_lo * b_hi;
    // At most (2^16 − 1)² + 2·(2^16 − 1) = 2^32 − 1: no overflow.
    let mid = (lo_lo >> 16u) + (hi_lo & 0xffffu) + lo_hi;
    return a_hi * b_hi + (hi_lo >> 16u) + (mid >> 16u);
}

fn pixel_seed(px: Pixel) -> u32 {
    return px.seed;
}

// Dimension groups: 0 = film; vertex k (k >= 1) uses 2k - 1 for the BSDF and 2k for the light.
fn bsdf_group(vertex: u32) -> u32 { return 2u * vertex - 1u; }
fn light_group(vertex: u32) -> u32 { return 2u * vertex; }

// The path's identity: which pixel of the batch and which sample of that pixel.
struct PathId {
    pixel: u32,
    sample: u32,
}

fn path_id(path: u32) -> PathId {
    let g = params.wave_base + path;
    let pixel = g / params.spp;
    return PathId(pixel, pixels[pixel].first_sample + g % params.spp);
}

// Seed of the stochastic alpha test for one ray of one path sample.
fn alpha_seed(pixel_seed_v: u32, sample: u32, depth: u32) -> u32 {
    return hash_combine(hash_combine(pixel_seed_v ^ 0xa5a5a5a5u, sample), depth);
}

// ---------------------------------------------------------------------------------------------
// Geometry helpers
// ---------------------------------------------------------------------------------------------

fn xform_point(m: mat3x4<f32>, p: vec3<f32>) -> vec3<f32> {
    let h = vec4<f32>(p, 1.0);
    return vec3<f32>(dot(m[0], h), dot(m[1], h), dot(m[2], h));
}

fn xform_vector(m: mat3x4<f32>, v: vec3<f32>) -> vec3<f32> {
    return vec3<f32>(dot(m[0].xyz, v), dot(m[1].xyz, v), dot(m[2].xyz, v));
}

// Normal transform: inverse transpose, i.e. the transpose of object_from_world's 3x3 part.
fn xform_normal(object_from_world: mat3x4<f32>, n: vec3<f32>) -> vec3<f32> {
    return object_from_world[0].xyz * n.x + object_from_world[1].xyz * n.y + object_from_world[2].xyz * n.z;
}

// Wächter & Binder, "A Fast and Robust Method for Avoiding Self-Intersection" (Ray Tracing Gems, ch. 6).
fn offset_ray(p: vec3<f32>, n: vec3<f32>) -> vec3<f32> {
    let of_i = vec3<i32>(256.0 * n);
    let p_i = vec3<f32>(
        bitcast<f32>(bitcast<i32>(p.x) + select(of_i.x, -of_i.x, p.x < 0.0)),
        bitcast<f32>(bitcast<i32>(p.y) + select(of_i.y, -of_i.y, p.y < 0.0)),
        bitcast<f32>(bitcast<i32>(p.z) + select(of_i.z, -of_i.z, p.z < 0.0)),
    );
    let small = abs(p) < vec3<f32>(1.0 / 32.0);
    return select(p_i, p + (1.0 / 65536.0) * n, small);
}

fn luminance(c: vec3<f32>) -> f32 {
    return dot(c, vec3<f32>(0.2126, 0.7152, 0.0722));
}

fn is_finite3(v: vec3<f32>) -> bool {
    // NaN fails every comparison; Inf fails the bound.
    return all(abs(v) <= vec3<f32>(3.0e38));
}

// Orthonormal basis around n (Duff et al. 2017).
fn basis(n: vec3<f32>) -> mat3x3<f32> {
    let s = select(-1.0, 1.0, n.z >= 0.0);
    let a = -1.0 / (s + n.z);
    let b = n.x * n.y * a;
    let t = vec3<f32>(1.0 + s * n.x * n.x * a, s * b, -s * n.x);
    let bt = vec3<f32>(b, s + n.y * n.y * a, -n.y);
    return mat3x3<f32>(t, bt, n);
}

// ---------------------------------------------------------------------------------------------
// Textures: RGBA8 texels packed in one buffer; sRGB decoded per texel before bilinear filtering.
// ---------------------------------------------------------------------------------------------

fn srgb_to_linear(c: vec3<f32>) -> vec3<f32> {
    let lo = c / 12.92;
    let hi = pow((c + vec3<f32>(0.055)) / 1.055, vec3<f32>(2.4));
    return select(hi, lo, c <= vec3<f32>(0.04045));
}

fn wrap_coord(c: i32, n: i32, mode: u32) -> i32 {
    if (mode == 1u) {
        return clamp(c, 0, n - 1);
    }
    if (mode == 2u) {
        let period = 2 * n;
        var m = c % period;
        if (m < 0) { m += period; }
        return select(m, period - 1 - m, m >= n);
    }
    var m = c % n;
    if (m < 0) { m += n; }
    return m;
}

// mode 0: colour (sRGB decoded, alpha linear); 1: linear data; 2: alpha thresholded at `cutoff` per texel.
fn fetch_texel(img: ImageInfo, x: i32, y: i32, mode: u32, cutoff: f32) -> vec4<f32> {
    let t = unpack4x8unorm(texels[img.offset + u32(y) * img.width + u32(x)]);
    if (mode == 0u) {
        return vec4<f32>(srgb_to_linear(t.rgb), t.a);
    }
    if (mode == 2u) {
        return vec4<f32>(t.rgb, select(0.0, 1.0, t.a >= cutoff));
    }
    return t;
}

fn sample_texture(slot: TexSlot, uv_in: vec2<f32>, mode: u32, cutoff: f32) -> vec4<f32> {
    let img = images[slot.image];
    let uvh = vec3<f32>(uv_in, 1.0);
    let uv = vec2<f32>(dot(slot.m0, uvh), dot(slot.m1, uvh));
    let size = vec2<f32>(f32(img.width), f32(img.height));
    let ws = slot.sampler & 3u;
    let wt = (slot.sampler >> 2u) & 3u;
    let w = i32(img.width);
    let h = i32(img.height);
    let p = uv * size - vec2<f32>(0.5);
    if ((slot.sampler & 16u) != 0u) {
        let q = vec2<i32>(floor(p + vec2<f32>(0.5)));
        return fetch_texel(img, wrap_coord(q.x, w, ws), wrap_coord(q.y, h, wt), mode, cutoff);
    }
    let f = floor(p);
    let t = p - f;
    let x0 = wrap_coord(i32(f.x), w, ws);
    let x1 = wrap_coord(i32(f.x) + 1, w, ws);
    let y0 = wrap_coord(i32(f.y), h, wt);
    let y1 = wrap_coord(i32(f.y) + 1, h, wt);
    let a = mix(fetch_texel(img, x0, y0, mode, cutoff), fetch_texel(img, x1, y0, mode, cutoff), t.x);
    let b = mix(fetch_texel(img, x0, y1, mode, cutoff), fetch_texel(img, x1, y1, mode, cutoff), t.x);
    return mix(a, b, t.y);
}

fn tri_uv(tri: u32, b1: f32, b2: f32) -> vec2<f32> {
    let ti = tri_info[tri];
    let a = vertices[ti.v[0]];
    let b = vertices[ti.v[1]];
    let c = vertices[ti.v[2]];
    return vec2<f32>(a.u, a.v) * (1.0 - b1 - b2) + vec2<f32>(b.u, b.v) * b1 + vec2<f32>(c.u, c.v) * b2;
}

// Opacity of a material at a surface point (1 for opaque materials).
fn opacity(m: Material, uv: vec2<f32>) -> f32 {
    if ((m.flags & MAT_MASK) != 0u) {
        if (m.base_tex.image == NONE) {
            return select(0.0, 1.0, m.base_color.a >= m.alpha_cutoff);
        }
        // Factor × texel alpha, thresholded per texel, then filtered.
        let t = sample_texture(m.base_tex, uv, 2u, m.alpha_cutoff / max(m.base_color.a, 1e-6));
        return t.a;
    }
    if ((m.flags & MAT_BLEND) != 0u) {
        var a = m.base_color.a;
        if (m.base_tex.image != NONE) {
            a *= sample_texture(m.base_tex, uv, 1u, 0.0).a;
        }
        return a;
    }
    return 1.0;
}

// ---------------------------------------------------------------------------------------------
// What a traversal answers. `trace` itself is in one of the traversal files (traverse_bvh.wgsl, the
// software BVH; traverse_ray_query.wgsl, the driver's acceleration structure): each kernel module is
// this file, one traversal file, then its stage file.
// ---------------------------------------------------------------------------------------------

// The closest accepted hit: tri indexes `tris` (leaf order), instance is within the frame; tri = NONE
// on a miss.
struct Hit {
    t: f32,
    b1: f32,
    b2: f32,
    tri: u32,
    instance: u32,
}

// The stochastic opacity test of a candidate hit, the same in both traversals: a pure function of
// (seed, triangle, barycentrics), so the set of accepted hits does not depend on the order in which a
// traversal meets them.
fn alpha_passes(tri: u32, b1: f32, b2: f32, seed: u32) -> bool {
    let m = materials[tri_info[tri].material];
    let a = opacity(m, tri_uv(tri, b1, b2));
    let u = f32(hash_combine(seed, tri) >> 8u) * (1.0 / 16777216.0);
    return u >= a;
}
