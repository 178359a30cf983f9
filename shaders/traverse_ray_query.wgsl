// traverse_ray_query — `trace` through the driver's acceleration structure (VK_KHR_ray_query; the
// hardware's where it has ray-tracing units, lavapipe's own BVH on the CPU). renderer/src/accel.rs
// builds it: one BLAS per mesh (an opaque geometry, committed by the traversal itself, and an
// alpha-tested one whose candidates this file confirms with `alpha_passes`), one TLAS over every
// placement of the frame range, each entry tagged with the frames it holds (a wave mixes frames, and
// WGSL cannot choose an acceleration structure per lane). A module with this file starts with
// `enable wgpu_ray_query;` (renderer/src/shaders.rs puts it first).

// One TLAS entry, indexed by its custom index.
struct RqInstance {
    // The instance it places (index within a frame, as `Hit.instance`).
    instance: u32,
    // The frames (of the scene's range) it holds; a candidate of another frame is skipped.
    frame_lo: u32,
    frame_hi: u32,
    // Bit g: BLAS geometry g holds alpha-tested triangles.
    alpha_geos: u32,
    // Where geometries 0 and 1 start in `rq_tris`.
    geo0: u32,
    geo1: u32,
    pad0: u32,
    pad1: u32,
}

@group(0) @binding(16) var scene_as: acceleration_structure;
@group(0) @binding(17) var<storage, read> rq_instances: array<RqInstance>;
// BLAS primitive order → triangle index in `tris` (the software path's leaf order, which the opacity
// test's hash and the shading data are keyed by).
@group(0) @binding(18) var<storage, read> rq_tris: array<u32>;

fn rq_tri(ri: RqInstance, geometry: u32, primitive: u32) -> u32 {
    return rq_tris[select(ri.geo0, ri.geo1, geometry == 1u) + primitive];
}

// Traces a world-space ray in frame `frame` (index into the scene's frame range): the closest accepted
// hit, or with `any_hit` the first one found.
fn trace(frame: u32, o: vec3<f32>, d: vec3<f32>, tmax: f32, any_hit: bool, seed: u32) -> Hit {
    var rq: ray_query;
    let flags = select(RAY_FLAG_NONE, RAY_FLAG_TERMINATE_ON_FIRST_HIT, any_hit);
    // Vulkan accepts t in [tmin, tmax] where the software test takes (0, tmax): the difference is a hit
    // at exactly 0 or exactly tmax, which offset ray origins and shadow rays ending short of their
    // target keep from mattering (the two paths' pictures are compared in traversal.rs).
    rayQueryInitialize(&rq, scene_as, RayDesc(flags, 0xffu, 0.0, tmax, o, d));
    // Only non-opaque candidates come here: alpha-tested triangles, and every triangle of an entry
    // that holds some frames only.
    while (rayQueryProceed(&rq)) {
        let c = rayQueryGetCandidateIntersection(&rq);
        let ri = rq_instances[c.instance_custom_data];
        if (frame < ri.frame_lo || frame > ri.frame_hi) {
            continue;
        }
        if (((ri.alpha_geos >> c.geometry_index) & 1u) != 0u) {
            let k = rq_tri(ri, c.geometry_index, c.primitive_index);
            if (alpha_passes(k, c.barycentrics.x, c.barycentrics.y, seed)) {
                continue;
            }
        }
        rayQueryConfirmIntersection(&rq);
    }
    let h = rayQueryGetCommittedIntersection(&rq);
    if (h.kind == RAY_QUERY_INTERSECTION_NONE) {
        return Hit(tmax, 0.0, 0.0, NONE, NONE);
    }
    let ri = rq_instances[h.instance_custom_data];
    return Hit(h.t, h.barycentrics.x, h.barycentrics.y, rq_tri(ri, h.geometry_index, h.primitive_index), ri.instance);
}
